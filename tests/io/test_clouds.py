"""vtcm_jax.io.clouds: loaders, validation, back-projection and fusion, table removal, padding."""

from __future__ import annotations

import os

import numpy as np
import pytest
import trimesh

from vtcm_jax.errors import InputError
from vtcm_jax.geometry import camera
from vtcm_jax.io import clouds as pointcloud


@pytest.fixture
def cloud(rng):
    p = rng.normal(size=(200, 3)) * [0.03, 0.02, 0.01]
    return p + [0.0, 0.0, 0.02]


def test_load_npy_xyz_csv_ply(tmp_path, cloud):
    np.save(tmp_path / "a.npy", cloud)
    np.savetxt(tmp_path / "b.xyz", cloud)
    np.savetxt(tmp_path / "c.csv", np.c_[cloud, np.ones(len(cloud))], delimiter=",",
               header="x,y,z,intensity")
    trimesh.PointCloud(cloud).export(tmp_path / "d.ply")
    for name in ("a.npy", "b.xyz", "c.csv", "d.ply"):
        got = pointcloud.load_cloud(str(tmp_path / name))
        assert got.dtype == np.float64 and got.shape == cloud.shape, name
        np.testing.assert_allclose(got, cloud, atol=1e-6, err_msg=name)
    # float64 kept: 1e5 m from the origin a float32 cloud would be quantised to 8 mm
    np.save(tmp_path / "far.npy", cloud + 1e5)
    np.testing.assert_allclose(pointcloud.load_cloud(str(tmp_path / "far.npy")) - 1e5, cloud,
                               atol=1e-9)


PCD_HEAD = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\n"
            "SIZE {size}\nTYPE {type}\nCOUNT {count}\nWIDTH {n}\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n")


def _pcd_binary(path, cloud, n=None, data="binary"):
    """A PCL-style binary PCD: x y z float32, a packed uint32 rgb, a 2-float normal-curvature
    pair (COUNT 2) and PCL's padding field "_"."""
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4"), ("nc", "<f4", (2,)),
                   ("_", "u1", (4,))])
    rec = np.zeros(len(cloud), dt)
    rec["x"], rec["y"], rec["z"] = cloud.T
    rec["rgb"], rec["nc"] = 0xFF8000, 7.0
    head = PCD_HEAD.format(fields="x y z rgb normal_curvature _", size="4 4 4 4 4 1",
                           type="F F F U F U", count="1 1 1 1 2 4", n=n or len(cloud), data=data)
    path.write_bytes(head.encode() + rec.tobytes())
    return str(path)


def test_load_pcd_ascii_and_binary(tmp_path, cloud):
    """PCD files written by hand (the PCL v0.7 layout) give the x, y, z columns they were made
    from; other fields are skipped, NaN points (PCL's "no return") dropped with a warning."""
    rows = np.c_[cloud[:, :1], np.arange(len(cloud)), cloud[:, 1:], np.full(len(cloud), 0.5)]
    head = PCD_HEAD.format(fields="x intensity y z curvature", size="4 4 4 4 4", type="F U F F F",
                           count="1 1 1 1 1", n=len(cloud), data="ascii")
    body = "\n".join(" ".join(repr(float(v)) for v in r) for r in rows)
    (tmp_path / "a.pcd").write_text(head + body + "\n")
    np.testing.assert_allclose(pointcloud.load_cloud(str(tmp_path / "a.pcd")), cloud, rtol=1e-12)
    nan = cloud.copy()
    nan[[3, 50]] = np.nan
    with pytest.warns(UserWarning, match="dropped 2"):
        got = pointcloud.load_cloud(_pcd_binary(tmp_path / "b.pcd", nan))
    want = np.delete(cloud, [3, 50], 0).astype(np.float32)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("case, match", [
    ("truncated", "bytes of binary data, the header says 200 points"),
    ("compressed", "binary_compressed PCD is not supported; save it as ascii or binary"),
    ("short_ascii", "150 points, the header says 200"),
    ("sizes", "FIELDS, SIZE, TYPE and COUNT do not match"),
    ("no_z", "no scalar z field"),
    ("width", "WIDTH is missing or not integers"),
    ("no_data", "no DATA line"),
])
def test_bad_pcd(tmp_path, cloud, case, match):
    path = tmp_path / "a.pcd"
    if case in ("truncated", "compressed"):
        _pcd_binary(path, cloud, data="binary_compressed" if case == "compressed" else "binary")
        if case == "truncated":
            path.write_bytes(path.read_bytes()[:-100])
    else:
        head = PCD_HEAD.format(fields="x y z", size="4 4 4", type="F F F", count="1 1 1",
                               n=len(cloud), data="ascii")
        head = {"sizes": head.replace("SIZE 4 4 4", "SIZE 4 4"),
                "no_z": head.replace("FIELDS x y z", "FIELDS x y w"),
                "width": head.replace(f"WIDTH {len(cloud)}", "WIDTH many"),
                "no_data": head.replace("DATA ascii\n", "")}.get(case, head)
        body = cloud[:150] if case == "short_ascii" else cloud
        path.write_text(head + "\n".join(" ".join(map(str, r)) for r in body) + "\n")
    with pytest.raises(InputError, match=match) as e:
        pointcloud.load_cloud(str(path))
    assert str(e.value).startswith(f"{path}: ") and "\n" not in str(e.value)


def test_truncated_ply_is_refused(tmp_path, cloud):
    """trimesh reads a cut ASCII PLY as the points it holds: the header's count is checked."""
    head = "ply\nformat ascii 1.0\nelement vertex {n}\n" + "".join(
        f"property float {c}\n" for c in "xyz") + "end_header\n"
    body = "\n".join(" ".join(map(str, r)) for r in cloud[:20]) + "\n"
    (tmp_path / "cut.ply").write_text(head.format(n=500) + body)
    with pytest.raises(InputError, match="header says 500 vertices, the file holds 20") as e:
        pointcloud.load_cloud(str(tmp_path / "cut.ply"))
    assert "cut.ply" in str(e.value)
    (tmp_path / "whole.ply").write_text(head.format(n=20) + body)  # the same rows, consistent
    np.testing.assert_allclose(pointcloud.load_cloud(str(tmp_path / "whole.ply")), cloud[:20],
                               atol=1e-6)


@pytest.mark.parametrize("dtype", [bool, np.complex128, "U8", "O",
                                   [("x", "f4"), ("y", "f4"), ("z", "f4")]])
def test_npy_of_non_coordinates_is_refused(tmp_path, cloud, dtype):
    """bool (read as 0/1), complex (imaginary part dropped), strings, objects and structured
    arrays are not coordinates; integers are."""
    a = (cloud > 0 if dtype is bool else cloud[:, 0] if isinstance(dtype, list)
         else cloud).astype(dtype)
    np.save(tmp_path / "a.npy", a, allow_pickle=True)
    with pytest.raises(InputError) as e:
        pointcloud.load_cloud(str(tmp_path / "a.npy"))
    msg = str(e.value)
    assert msg.startswith(f"{tmp_path / 'a.npy'}: ") and "\n" not in msg
    assert "Python objects" in msg if dtype == "O" else f"dtype {np.dtype(dtype)}" in msg, msg
    with pytest.raises(InputError, match="not coordinates"):
        pointcloud.validate_cloud(cloud > 0)
    mm = np.round(cloud * 1e3).astype(np.int16)  # integer millimetres: a cloud, wrong unit
    np.save(tmp_path / "i.npy", mm)
    with pytest.warns(UserWarning, match="look like mm"):
        np.testing.assert_array_equal(pointcloud.load_cloud(str(tmp_path / "i.npy")), mm)


def test_folder_and_fifo_are_named_as_such(tmp_path):
    os.mkfifo(tmp_path / "pipe.npy")
    with pytest.raises(InputError, match="pipe.npy: not a regular file"):
        pointcloud.load_cloud(str(tmp_path / "pipe.npy"))
    with pytest.raises(InputError, match="is a folder"):
        pointcloud.load_cloud(str(tmp_path))
    assert not pointcloud.is_cloud_file(str(tmp_path / "pipe.npy"))


def test_stray_points_are_named_not_taken_for_a_unit_or_a_line(cloud, tmp_path):
    """One point far from a good cloud: at 5 m the warning says stray points (not millimetres);
    at 1e6 m the rank test's "line" names the stray point as the cause; a symbolic link to
    itself is named as such; beyond MAX_COORD a cloud is refused."""
    one = np.r_[cloud, [[5.0, 5.0, 5.0]]]
    msg = pointcloud.unit_warning(one, name="c")
    assert "98 % of the points span" in msg and "stray points" in msg and "look like" not in msg
    assert "look like mm" in pointcloud.unit_warning(cloud * 1e3, name="c")
    with pytest.raises(InputError, match=r"on a line at the scale set by 1 point\(s\)"):
        pointcloud.validate_cloud(np.r_[cloud, [[1e6, 1e6, 1e6]]])
    with pytest.raises(InputError, match=r"on a line$"):  # a real line: no note
        pointcloud.validate_cloud(np.linspace(0, 1, 50)[:, None] * [1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="beyond the 1e\\+09 m"):
        pointcloud.validate_cloud(cloud * 1e12)
    pointcloud.validate_cloud(cloud + 1e8)  # far but representable: accepted
    os.symlink("loop.npy", tmp_path / "loop.npy")
    with pytest.raises(InputError, match="loop.npy: a symbolic link that loops or leads nowhere"):
        pointcloud.load_cloud(str(tmp_path / "loop.npy"))


def test_load_mesh_samples_its_surface(tmp_path):
    """A mesh file gives MESH_SAMPLES points uniform on its surface (a box mesh has only 8
    vertices), the same points every time."""
    half = np.array([0.03, 0.02, 0.015])
    trimesh.creation.box(2 * half).export(tmp_path / "b.stl")
    got = pointcloud.load_cloud(str(tmp_path / "b.stl"))
    assert got.shape == (pointcloud.MESH_SAMPLES, 3)
    r = np.abs(got) / half
    on = np.isclose(r, 1.0, atol=1e-5)
    assert on.any(1).all() and (r <= 1 + 1e-5).all()  # every point on a face
    # faces hit in proportion to their area: the pair normal to axis k has area 4 prod(half)/h_k
    share = on.sum(0) / on.sum()
    area = np.prod(half) / half
    np.testing.assert_allclose(share, area / area.sum(), atol=0.03)
    np.testing.assert_array_equal(pointcloud.load_cloud(str(tmp_path / "b.stl")), got)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    sphere.export(tmp_path / "m.obj")
    pts = pointcloud.load_cloud(str(tmp_path / "m.obj"))
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 0.05, rtol=0.02)  # on its facets


@pytest.mark.parametrize("content, match", [
    (b"", "empty"), (b"1 2 3\n4 5 6\n", "need at least 10"), (b"hello\n", "not numeric"),
    (b"\x89PNG\r\n\x1a\n\x00\x00garbage", "not"),
])
def test_bad_text_files(tmp_path, content, match):
    path = tmp_path / "bad.txt"
    path.write_bytes(content)
    with pytest.raises(InputError, match=match) as e:
        pointcloud.load_cloud(str(path))
    assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_bad_npy_and_missing_file(tmp_path):
    np.save(tmp_path / "img.npy", np.zeros((4, 5, 6)))
    with pytest.raises(InputError, match="N x 3"):
        pointcloud.load_cloud(str(tmp_path / "img.npy"))
    (tmp_path / "junk.ply").write_bytes(b"not a ply file at all")
    with pytest.raises(InputError, match="junk.ply"):
        pointcloud.load_cloud(str(tmp_path / "junk.ply"))
    with pytest.raises(InputError, match="no such file"):
        pointcloud.load_cloud(str(tmp_path / "nope.npy"))


def test_validate_line_plane_nan(cloud):
    t = np.linspace(0, 1, 50)[:, None]
    with pytest.raises(InputError, match="line"):
        pointcloud.validate_cloud(t * [1.0, 2.0, 3.0])
    plane = np.c_[np.random.default_rng(1).normal(size=(50, 2)), np.zeros(50)]
    with pytest.raises(InputError, match="plane"):
        pointcloud.validate_cloud(plane @ np.linalg.qr(np.ones((3, 3)) + np.eye(3))[0])
    with pytest.raises(InputError, match="empty"):
        pointcloud.validate_cloud(np.zeros((0, 3)))
    bad = cloud.copy()
    bad[:5, 1] = np.nan
    bad[5, 0] = np.inf
    with pytest.warns(UserWarning, match="dropped 6"):
        got = pointcloud.validate_cloud(bad)
    np.testing.assert_allclose(got, cloud[6:], atol=1e-6)
    bad[6:-5] = np.nan
    with pytest.raises(InputError, match="only 5"):
        pointcloud.validate_cloud(bad)


def _table_depth(cam):
    """Depth image of the table plane z = 0 by ray-plane intersection (NumPy reference)."""
    rays = np.asarray(camera.pixel_rays(cam), np.float64)
    c = np.asarray(cam.position, np.float64)
    s = -c[2] / rays[..., 2]
    p = c + s[..., None] * rays
    pc = p @ np.asarray(cam.R_cw, np.float64).T + np.asarray(cam.t_cw, np.float64)
    return pc[..., 2], p


def test_backprojection_and_fusion_of_three_views():
    cams = camera.initial_view_cameras(height=24, width=32)
    depths, truth = zip(*(_table_depth(c) for c in cams), strict=True)
    depths = [d.copy() for d in depths]
    depths[0][:3] = np.nan  # no return on some pixels
    fused = pointcloud.fuse_views(cams, depths)
    assert fused.shape == (3 * 24 * 32 - 3 * 32, 3)
    want = np.concatenate([truth[0][3:].reshape(-1, 3), truth[1].reshape(-1, 3),
                           truth[2].reshape(-1, 3)])
    np.testing.assert_allclose(fused, want, atol=2e-4)
    np.testing.assert_allclose(fused[:, 2], 0.0, atol=2e-4)
    with pytest.raises(InputError, match="depth image"):
        pointcloud.fuse_views(cams[:1], [np.ones((5, 5))])


def test_remove_table_height_and_ransac(rng, cloud):
    table = np.c_[rng.uniform(-0.2, 0.2, (500, 2)), rng.normal(0, 0.0003, 500)]
    obj = cloud[cloud[:, 2] > 0.004]
    pts = np.concatenate([table, obj])
    kept = pointcloud.remove_table(pts, threshold=0.002)
    np.testing.assert_allclose(np.sort(kept[:, 2]), np.sort(obj[:, 2]).astype(np.float32))
    # tilted table: only RANSAC finds it
    R = trimesh.transformations.rotation_matrix(0.2, [1, 0, 0])[:3, :3]
    kept = pointcloud.remove_table(pts @ R.T, threshold=0.002, method="ransac", key=0)
    assert len(kept) == len(obj)
    with pytest.raises(InputError, match="key"):
        pointcloud.remove_table(pts, method="ransac")


def test_pad_clouds_capacity_and_mask(rng):
    clouds = [rng.normal(size=(n, 3)) for n in (10, 100, 70)]
    pts, mask = pointcloud.pad_clouds(clouds)
    assert pts.shape == (3, 128, 3) and mask.sum(1).tolist() == [10, 100, 70]
    np.testing.assert_allclose(pts[1, :100], clouds[1], rtol=1e-6)
    assert np.all(pts[0, 10:] == 0)
    with pytest.raises(InputError, match="capacity"):
        pointcloud.pad_clouds(clouds, capacity=50)
