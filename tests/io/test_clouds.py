"""vtcm_jax.io.clouds: loaders, validation, back-projection and fusion, table removal, padding."""

from __future__ import annotations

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
        assert got.dtype == np.float32 and got.shape == cloud.shape, name
        np.testing.assert_allclose(got, cloud, atol=1e-6, err_msg=name)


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
