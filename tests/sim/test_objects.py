"""Object specs: paper30, JSON parsing errors, support spheres (host-side, no MJX)."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from vtcm_jax.errors import InputError
from vtcm_jax.geometry import superquadric as sq
from vtcm_jax.sim import objects as O
from vtcm_jax.sim import scene, sets


def test_paper30_set():
    s = O.paper30()
    assert len(s) == 30 and len({o.name for o in s}) == 30
    masses = np.array([o.mass for o in s[:20]])
    assert masses.min() >= 0.07 and masses.max() <= 1.0
    # similar shapes carry different masses: some identical geometries with different masses
    geo = {}
    for o in s[:20]:
        geo.setdefault((o.geom, o.size, o.mesh_key), set()).add(o.mass)
    assert sum(len(m) > 1 for m in geo.values()) >= 4
    for o in s:  # no tipping when pushed at the centre height
        assert o.friction * o.beta[4] < 0.8 * min(o.beta[2], o.beta[3])


def test_support_friction_moment_matches_uniform_pressure():
    """Support spheres' mean distance = c of the true footprint, and within 2 % of the
    superquadric's friction_moment_ratio (what the analytic model uses)."""
    for o in O.paper30():
        p = scene.support_points(o)
        c_sim = np.mean(np.linalg.norm(p, axis=1))
        c_true = O.mean_distance(O.footprint_polygon(o))
        c_sq = float(sq.friction_moment_ratio(o.beta[1], o.beta[2], o.beta[3]))
        assert abs(c_sim / c_true - 1) < 1e-6, o.name
        assert abs(c_sim / c_sq - 1) < 0.02, o.name
        assert np.allclose(p.mean(0), 0, atol=1e-9)  # centre of pressure at the COM
        # inside the footprint
        r = O.polygon_radius(O.footprint_polygon(o), np.arctan2(p[:, 1], p[:, 0]))
        assert np.all(np.linalg.norm(p, axis=1) < r), o.name


def test_mean_distance_closed_forms():
    # disc: 2R/3; square side L: 0.3826 L (METHOD.md Sec. 4)
    disc = O.footprint_polygon(O.cylinder("c", 0.05, 0.02, 0.1), n=2000)
    assert O.mean_distance(disc) == pytest.approx(2 * 0.05 / 3, rel=1e-4)
    sqr = O.footprint_polygon(O.box("b", (0.03, 0.03, 0.02), 0.1))
    assert O.mean_distance(sqr) == pytest.approx(0.3826 * 0.06, rel=1e-3)


def test_scene_contacts_and_frictions():
    """Equal support normal forces at rest (uniform pressure); effective pair frictions."""
    o = O.box("b", (0.05, 0.03, 0.02), 0.4)
    m = scene.build_model(o)
    d = mujoco.MjData(m)
    d.qpos[4] = -0.05 - scene.PUSHER_RADIUS + 1e-4  # pad slightly into the -x face
    d.ctrl[:] = d.qpos[4:6]
    mujoco.mj_step(m, d, 100)
    fn, pair_mu = [], {}
    for i in range(d.ncon):
        c = d.contact[i]
        f = np.zeros(6)
        mujoco.mj_contactForce(m, d, i, f)
        names = {m.geom(c.geom1).name, m.geom(c.geom2).name}
        if "table" in names:
            fn.append(f[0])
            pair_mu["table"] = c.friction[0]
        else:
            pair_mu[tuple(sorted(names))] = c.friction[0]
    fn = np.array(fn)
    assert len(fn) == scene.N_SUPPORT
    assert fn.sum() == pytest.approx(o.mass * 9.81, rel=2e-2)
    assert fn.std() / fn.mean() < 0.05
    assert pair_mu["table"] == pytest.approx(0.3)
    assert pair_mu[("pad", "shape")] == pytest.approx(scene.MU_R)


def _spec(**obj):
    base = {"name": "x", "shape": {"type": "box", "half_extents": [0.03, 0.02, 0.02]},
            "mass": 0.2}
    base.update(obj)
    return {"objects": [{"name": "ok", "shape": {"type": "cylinder", "radius": 0.03,
                                                 "half_height": 0.02}, "mass": 0.1}, base]}


@pytest.mark.parametrize("obj, msg", [
    (dict(mass=-0.1), "objects[1].mass: must be > 0"),
    (dict(mass="heavy"), "objects[1].mass: not a number"),
    (dict(friction=0), "objects[1].friction: must be > 0"),
    (dict(friction=5), "objects[1].friction: 5 is above 3"),
    (dict(name=".hidden"), "objects[1].name: missing or not a simple name"),
    (dict(shape={"type": "torus"}), "objects[1].shape.type: unknown type 'torus'"),
    (dict(shape={"type": "box", "half_extents": [0.1, 0.1]}),
     "objects[1].shape.half_extents: expected a list of 3 numbers"),
    (dict(shape={"type": "mesh", "path": "nope.stl"}), "objects[1].shape.path: no such file: "),
    (dict(shape={"type": "mesh", "path": "."}), "objects[1].shape.path: is a folder: "),
    (dict(name="a" * 201), "objects[1].name: 201 characters, at most 200"),  # names log files
    (dict(shape={"type": "superquadric", "eps1": 3, "eps2": 1, "semi_axes": [0.1, 0.1, 0.1]}),
     "objects[1].shape.eps1: must be in [0.1, 2]"),
    (dict(shape={"type": "prism", "sides": 2, "radius": 0.1, "half_height": 0.1}),
     "objects[1].shape.sides: must be an integer >= 3"),
    (dict(name="ok"), "objects[1].name: duplicate name 'ok'"),
    (dict(mass=True), "objects[1].mass: not a number: True"),  # JSON true is not 1 kg
    (dict(mass="0.5"), "objects[1].mass: not a number: '0.5'"),
    # what the cameras cannot see: a box given in millimetres, a speck
    (dict(shape={"type": "box", "half_extents": [30, 20, 20]}),
     "objects[1].shape: semi-axes [30.0, 20.0, 20.0] m are outside [0.005, 0.15] m"),
    (dict(shape={"type": "cylinder", "radius": 0.0002, "half_height": 0.01}),
     "objects[1].shape: semi-axes"),
    (dict(mass=0.0005), "objects[1].mass: 0.0005 kg is below 0.001 kg"),
    # a 1 g needle on ice: 0.098 mN, under the FT 300-S's 10 mN step (sensors.FT300_LSB)
    (dict(mass=0.001, friction=0.01), "objects[1]: sliding force friction x mass x g = 0.098 "
     "mN is below the force sensor's 10 mN step"),
    # friction x mass x g = 0.3 x 50 x 9.81 = 147 N: the pad's servo would sink 7 mm
    (dict(mass=50.0), "objects[1]: sliding force friction x mass x g = 147 N is above the 30 N"),
])
def test_bad_spec_names_the_field(obj, msg):
    with pytest.raises(InputError, match=None) as e:
        O.parse_spec(_spec(**obj))
    assert str(e.value).startswith(msg), str(e.value)


def test_spec_types_and_mesh_file(tmp_path):
    import trimesh

    mesh = trimesh.creation.box((0.06, 0.04, 0.03))
    mesh.export(tmp_path / "box.stl")
    spec = {"objects": [
        {"name": "m", "shape": {"type": "mesh", "path": "box.stl"}, "mass": 0.3},
        {"name": "p", "shape": {"type": "prism", "sides": 6, "radius": 0.03, "half_height": 0.02},
         "mass": 0.2},
        {"name": "q", "shape": {"type": "superquadric", "eps1": 0.5, "eps2": 0.5,
                                "semi_axes": [0.04, 0.03, 0.02]}, "mass": 0.2, "friction": 0.4},
        {"name": "e", "shape": {"type": "ellipsoid", "semi_axes": [0.04, 0.03, 0.02]},
         "mass": 0.2}]}
    p = tmp_path / "spec.json"
    p.write_text(json.dumps(spec))
    m, pr, q, e = sets.load_objects(str(p))
    assert m.geom == "mesh" and np.allclose(m.beta[2:], [0.03, 0.02, 0.015], atol=1e-3)
    assert m.beta[1] < 0.3  # a rectangle fits a box-like superellipse
    assert pr.geom == "mesh" and len(pr.vertices) == 12
    assert q.friction == 0.4 and q.beta == (0.5, 0.5, 0.04, 0.03, 0.02)
    assert e.geom == "ellipsoid"
    for s in (m, pr, q, e):  # every one compiles in MuJoCo
        assert scene.build_model(s).ngeom == 3 + scene.N_SUPPORT
    with pytest.raises(InputError, match="not valid JSON"):
        bad = tmp_path / "bad.json"
        bad.write_text("{")
        sets.load_objects(str(bad))
    # UTF-16 (what PowerShell's > writes) and Latin-1 are named, a byte-order mark is accepted
    (tmp_path / "u16.json").write_text(json.dumps(spec), encoding="utf-16")
    with pytest.raises(InputError, match=r"u16.json is not UTF-8 text \(byte 0\)"):
        sets.load_objects(str(tmp_path / "u16.json"))
    (tmp_path / "bom.json").write_text(json.dumps(spec), encoding="utf-8-sig")
    assert [o.name for o in sets.load_objects(str(tmp_path / "bom.json"))] == list("mpqe")
    (tmp_path / "dir.json").mkdir()
    with pytest.raises(InputError, match="dir.json is a folder, not a JSON spec file"):
        sets.load_objects(str(tmp_path / "dir.json"))
    with pytest.raises(InputError, match="cannot read mesh|holds no 3-D mesh"):
        (tmp_path / "junk.stl").write_text("not a mesh")
        O.parse_spec({"objects": [{"name": "j", "shape": {"type": "mesh", "path": "junk.stl"},
                                   "mass": 0.1}]}, str(tmp_path))


def test_flat_mesh_file_is_rejected_naming_the_field(tmp_path):
    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n")
    spec = {"objects": [{"name": "a", "shape": {"type": "mesh", "path": "flat.obj"}, "mass": 0.3}]}
    with pytest.raises(InputError, match=r"objects\[0\]\.shape\.path: .*flat"):
        O.parse_spec(spec, str(tmp_path))


def test_force_floor_is_the_sensor_step():
    from vtcm_jax.sim import sensors

    assert O.FORCE_MIN == sensors.FT300_LSB
