"""HDF5 interaction logs: round trip, atomic writes, validation errors."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest

from vtcm_jax.errors import InputError
from vtcm_jax.geometry import camera
from vtcm_jax.io import logs as L


def _inter(T=7, rng=None):
    rng = rng or np.random.default_rng(0)
    cams = {n: L.CameraRecord.from_camera(c) for n, c in
            zip(L.CAMERA_NAMES, [*camera.initial_view_cameras(), camera.observation_camera()],
                strict=True)}
    f = lambda *s: rng.random(s).astype(np.float32)
    return L.Interaction(
        name="cube", mass=0.3, friction=0.3, mu_r=0.5,
        beta=np.array([0.1, 0.1, 0.03, 0.03, 0.03], np.float32), poses=f(T + 1, 3),
        cameras=cams, view_depth=f(3, 120, 160), cloud=f(50, 3), contact=f(2),
        direction=np.array([1.0, 0.0], np.float32), speed=0.025, duration=T * 0.1, dt=0.1,
        images=f(T, 64, 64), forces=f(T, 2), time=((np.arange(T) + 1) * 0.1).astype(np.float32),
        pusher=_path(T, 0.025, 0.1, f(3)), pusher_radius=0.008)


def _path(T, speed, dt, start):
    """A pusher path ``[T+1, 3]`` moving at ``speed`` (m/s) along x from ``start``."""
    return (start + np.outer(np.arange(T + 1) * speed * dt, [1.0, 0.0, 0.0])).astype(np.float32)


def test_round_trip(tmp_path):
    a = _inter()
    p = L.write_interaction(str(tmp_path / "cube-0.h5"), a)
    b = L.read_interaction(p)
    for k in a._fields:
        va, vb = getattr(a, k), getattr(b, k)
        if k == "cameras":
            for n in L.CAMERA_NAMES:
                for x, y in zip(va[n], vb[n], strict=True):
                    np.testing.assert_allclose(x, y, rtol=1e-6)
        elif isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb)
        else:
            assert va == pytest.approx(vb) if isinstance(va, float) else va == vb
    assert b.steps == 7
    cam = b.cameras["observation"].to_camera()
    assert (cam.height, cam.width) == (64, 64)
    with h5py.File(p) as f:
        assert f.attrs["schema_version"] == L.SCHEMA_VERSION
    assert os.listdir(tmp_path) == ["cube-0.h5"]  # no temporary file left


def test_interrupted_write_leaves_no_file(tmp_path, monkeypatch):
    a = _inter()
    real = h5py.Group.create_group
    calls = []

    def boom(self, name, *args, **kw):
        calls.append(name.strip("/"))
        if name.strip("/") == "push":  # midway: object, cameras and views already written
            raise KeyboardInterrupt
        return real(self, name, *args, **kw)

    monkeypatch.setattr(h5py.Group, "create_group", boom)
    with pytest.raises(KeyboardInterrupt):
        L.write_interaction(str(tmp_path / "x.h5"), a)
    assert "push" in calls and "object" in calls
    assert os.listdir(tmp_path) == []
    # an interrupted overwrite keeps the old file intact
    monkeypatch.setattr(h5py.Group, "create_group", real)
    L.write_interaction(str(tmp_path / "x.h5"), a)
    monkeypatch.setattr(h5py.Group, "create_group", boom)
    with pytest.raises(KeyboardInterrupt):
        L.write_interaction(str(tmp_path / "x.h5"), a._replace(mass=9.0))
    assert os.listdir(tmp_path) == ["x.h5"]
    assert L.read_interaction(str(tmp_path / "x.h5")).mass == pytest.approx(0.3)


def _corrupt(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)


@pytest.mark.parametrize("fn, msg", [
    (lambda f: f.attrs.__setitem__("schema_version", 99), "schema_version 99 is not supported"),
    (lambda f: f.attrs.__delitem__("schema_version"), "missing attribute schema_version"),
    (lambda f: f.__delitem__("push"), "missing group /push"),
    (lambda f: f["steps"].__delitem__("forces"), "missing /steps/forces"),
    (lambda f: f["cameras"].__delitem__("view1"), "missing group /cameras/view1"),
    (lambda f: (f["object"].__delitem__("poses"),
                f["object"].create_dataset("poses", data=np.zeros((3, 3)))),
     r"poses has shape \(3, 3\), expected 8x3"),
    (lambda f: f["steps"]["forces"].__setitem__((0, 0), np.inf), "forces contains infinite"),
    (lambda f: f["steps"]["time"].__setitem__(0, np.nan), "/steps/time contains NaN"),
    (lambda f: f["object"].attrs.__delitem__("mass"), "missing attribute /object.mass"),
    (lambda f: (f["steps"].__delitem__("forces"),
                f["steps"].create_dataset("forces", data=h5py.Empty("f4"))),
     "/steps/forces is not numeric"),
    (lambda f: (f["steps"].__delitem__("forces"), f["steps"].create_group("forces")),
     "/steps/forces is a group, expected a dataset"),
])
def test_read_rejects_bad_files(tmp_path, fn, msg):
    p = L.write_interaction(str(tmp_path / "a.h5"), _inter())
    _corrupt(p, fn)
    with pytest.raises(InputError, match=msg):
        L.read_interaction(p)


def test_big_endian_datasets_read_as_written(tmp_path):
    a = _inter()
    p = L.write_interaction(str(tmp_path / "a.h5"), a)
    _corrupt(p, lambda f: (f["steps"].__delitem__("forces"),
                           f["steps"].create_dataset("forces", data=a.forces.astype(">f4"))))
    np.testing.assert_array_equal(L.read_interaction(p).forces, a.forces)


def test_read_rejects_non_hdf5(tmp_path):
    p = tmp_path / "a.h5"
    p.write_text("hello")
    with pytest.raises(InputError, match="not an HDF5 file"):
        L.read_interaction(str(p))
    with pytest.raises(InputError, match="no such file"):
        L.read_interaction(str(tmp_path / "missing.h5"))


def test_pusher_radius_default_and_bad_value(tmp_path):
    p = L.write_interaction(str(tmp_path / "a.h5"), _inter())
    with h5py.File(p, "a") as f:  # a log written before the attribute existed
        del f["push"].attrs["pusher_radius"]
    assert L.read_interaction(p).pusher_radius == L.DEFAULT_PUSHER_RADIUS
    with h5py.File(p, "a") as f:
        f["push"].attrs["pusher_radius"] = -0.01
    with pytest.raises(InputError, match="pusher_radius"):
        L.read_interaction(p)


def test_schema_1_logs_read_with_defaults(tmp_path):
    p = L.write_interaction(str(tmp_path / "a.h5"), _inter())
    with h5py.File(p, "a") as f:  # as vtcm_jax wrote it before schema 2
        f.attrs["schema_version"] = 1
        for k in ("simulator", "robot", "created_by"):
            del f.attrs[k]
    b = L.read_interaction(p)
    assert (b.simulator, b.robot, b.created_by) == ("mjx", "none", "unknown")


def test_simulator_robot_and_masked_frames_round_trip(tmp_path):
    a = _inter()
    img, frc = a.images.copy(), a.forces.copy()
    img[2], frc[3] = np.nan, np.nan  # masked frames: the filter skips them
    a = a._replace(simulator="mujoco", robot="ur5e-panda", images=img, forces=frc,
                   mass=float("nan"))  # unknown ground truth
    b = L.read_interaction(L.write_interaction(str(tmp_path / "a.h5"), a))
    assert (b.simulator, b.robot) == ("mujoco", "ur5e-panda")
    assert np.isnan(b.images[2]).all() and np.isnan(b.forces[3]).all() and np.isnan(b.mass)
    with h5py.File(tmp_path / "a.h5") as f:
        assert f.attrs["schema_version"] == L.SCHEMA_VERSION and f.attrs["simulator"] == "mujoco"


def test_schema_table_drives_the_docstring():
    for f in L.FIELDS:
        assert f.where in L.__doc__
    for f in L.CAMERA_FIELDS:
        assert f"/cameras/<name>{f.where}" in L.__doc__
    fields = {f.attr for f in L.FIELDS} | {"cameras"}
    assert fields == set(L.Interaction._fields)  # every record field has a schema entry
    assert {f.attr for f in L.CAMERA_FIELDS} == set(L.CameraRecord._fields)


@pytest.mark.parametrize("change, msg", [
    (dict(friction=-0.3), "/object.friction must be > 0"),
    (dict(direction=np.array([0.5, 0.0], np.float32)), "unit vector"),
    (dict(dt=-0.1), "/push.dt must be > 0"),
    (dict(mass=-1.0), "/object.mass must be > 0"),
    (dict(robot="kuka"), "/.robot must be one of"),
    # plausible physical ranges (a unit error would otherwise give a silent prior-like result)
    (dict(friction=1e9), "/object.friction = 1e[+]09 is above 3"),
    (dict(speed=25.0), "/push.speed = 25 m/s is above 2 m/s"),
    (dict(dt=10.0), "/push.dt = 10 s is above 1 s"),
    (dict(dt=0.2), "/steps/time is 0.1 s apart, but /push.dt is 0.2 s"),
    (dict(images=np.full((7, 64, 64), 3.0, np.float32)), "/steps/images = 3 is outside"),
    (dict(images=np.full((7, 64, 64), -0.5, np.float32)), "/steps/images = -0.5 is outside"),
])
def test_write_refuses_an_invalid_record(tmp_path, change, msg):
    with pytest.raises(InputError, match=msg):
        L.write_interaction(str(tmp_path / "a.h5"), _inter()._replace(**change))
    assert os.listdir(tmp_path) == []


def test_truncated_file_is_an_input_error(tmp_path):
    p = L.write_interaction(str(tmp_path / "a.h5"), _inter())
    with open(p, "r+b") as f:
        f.truncate(os.path.getsize(p) // 2)
    with pytest.raises(InputError, match="truncated or corrupt HDF5"):
        L.read_interaction(p)


def test_perception_and_approach_round_trip_and_default(tmp_path):
    a = _inter()
    appr = np.array([[0.9, -0.2], [1.1, -0.1], [np.nan, np.nan]], np.float32)
    a = a._replace(perception="realistic", approach_forces=appr)
    b = L.read_interaction(L.write_interaction(str(tmp_path / "a.h5"), a))
    assert b.perception == "realistic"
    np.testing.assert_array_equal(b.approach_forces, appr)
    with h5py.File(tmp_path / "a.h5", "a") as f:  # as a version 2 file: oracle, no window
        f.attrs["schema_version"] = 2
        del f["steps/approach_forces"]
        del f["initial_views"].attrs["perception"]
    c = L.read_interaction(str(tmp_path / "a.h5"))
    assert c.perception == "oracle" and c.approach_forces.shape == (0, 2)
    with pytest.raises(InputError, match="perception must be one of"):
        L.validate_interaction(a._replace(perception="magic"))
    with pytest.raises(InputError, match="approach_forces has shape"):
        L.validate_interaction(a._replace(approach_forces=np.zeros((3, 3), np.float32)))


def test_retreat_round_trips_and_older_files_read_without_it(tmp_path):
    back = np.array([[0.2, 0.1], [np.nan, 0.0], [0.3, 0.2]], np.float32)
    a = _inter()._replace(retreat_forces=back)
    b = L.read_interaction(L.write_interaction(str(tmp_path / "a.h5"), a))
    np.testing.assert_array_equal(b.retreat_forces, back)
    with h5py.File(tmp_path / "a.h5", "a") as f:  # as a version 5 file
        f.attrs["schema_version"] = 5
        del f["steps/retreat_forces"]
    assert L.read_interaction(str(tmp_path / "a.h5")).retreat_forces.shape == (0, 2)
    with pytest.raises(InputError, match="retreat_forces contains infinite"):
        L.validate_interaction(a._replace(retreat_forces=np.full((2, 2), np.inf, np.float32)))


def test_robot_joints_round_trip_default_and_checks(tmp_path):
    a = _inter(T=5)._replace(robot="ur5e-panda", simulator="mujoco")
    joints = np.random.default_rng(1).normal(0, 1, (6, L.ROBOT_JOINTS)).astype(np.float32)
    b = L.read_interaction(L.write_interaction(str(tmp_path / "a.h5"), a._replace(
        robot_joints=joints)))
    np.testing.assert_array_equal(b.robot_joints, joints)
    with h5py.File(tmp_path / "a.h5", "a") as f:  # as a version 3 file: no joint path
        f.attrs["schema_version"] = 3
        del f["steps/robot_joints"]
    assert L.read_interaction(str(tmp_path / "a.h5")).robot_joints.size == 0
    with pytest.raises(InputError, match=r"robot_joints has 5 rows, expected T\+1 = 6"):
        L.validate_interaction(a._replace(robot_joints=joints[:5]))
    with pytest.raises(InputError, match="expected 13 for ur5e-panda"):
        L.validate_interaction(a._replace(robot_joints=joints[:, :7]))
    with pytest.raises(InputError, match="robot is none"):
        L.validate_interaction(a._replace(robot="none", robot_joints=joints))
    with pytest.raises(InputError, match="robot_joints contains NaN"):
        L.validate_interaction(a._replace(robot_joints=np.full_like(joints, np.nan)))


def test_settings_round_trip_and_read_alone(tmp_path):
    """``/.settings`` (schema 5): written and read back whole, and by ``read_settings`` alone,
    which reads "" from a file without it and reports a non-HDF5 file as ``read_interaction``
    does."""
    p = str(tmp_path / "a.h5")
    L.write_interaction(p, _inter()._replace(settings='{"seed": 3}'))
    assert L.read_interaction(p).settings == '{"seed": 3}' == L.read_settings(p)
    with h5py.File(p, "r+") as f:
        del f.attrs["settings"]
    assert L.read_settings(p) == "" == L.read_interaction(p).settings
    bad = tmp_path / "b.h5"
    bad.write_text("junk")
    with pytest.raises(InputError, match="not an HDF5 file"):
        L.read_settings(str(bad))


def test_stack_cameras_of_records_equal_the_device_stack():
    """A log's camera records stacked on the host equal the cameras built one by one and
    stacked with jnp; records of two image sizes are refused."""
    import jax
    import jax.numpy as jnp

    cams = [*camera.initial_view_cameras(), camera.observation_camera()]
    recs = [L.CameraRecord.from_camera(c) for c in cams[:3]]
    got = camera.stack_cameras(recs)
    want = jax.tree.map(lambda *a: jnp.stack(a), *[r.to_camera() for r in recs])
    assert (got.height, got.width) == (want.height, want.width)
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, np.asarray(b)), got, want)
    assert isinstance(got.K, np.ndarray) and got.K.shape == (3, 3, 3)
    nested = camera.stack_cameras([got, got])  # a batch of batches gains a leading axis
    assert nested.K.shape == (2, 3, 3, 3)
    with pytest.raises(InputError, match="one image size"):
        camera.stack_cameras([recs[0], L.CameraRecord.from_camera(cams[3])])


# ----------------------------------------------------------------------------- robustness
def _written(tmp_path, fn=None) -> str:
    """A valid log, then changed by ``fn(open h5py.File)``."""
    p = L.write_interaction(str(tmp_path / "a.h5"), _inter())
    if fn is not None:
        _corrupt(p, fn)
    return p


def _loop(name):
    def fn(f):
        del f[name]
        f[name] = h5py.SoftLink("/" + name)  # a link to itself: h5py gives up (RuntimeError)
    return fn


@pytest.mark.parametrize("name", ["steps/forces", "steps/time", "object/beta", "push"])
def test_soft_link_loop_is_an_input_error(tmp_path, name):
    p = _written(tmp_path, _loop(name))
    with pytest.raises(InputError, match=f"a.h5: /{name}: cannot follow its HDF5 link"):
        L.read_interaction(p)


# (sizes far beyond any machine's memory: without the check, allocating fails at once rather
# than filling the memory, which a mere 15 GiB would do; the reviewer's case was 153 GiB)
@pytest.mark.parametrize("name, shape, dtype, gzip, size", [
    ("steps/images", (10**9, 64, 64), "f4", False, "15258.8 GiB"),  # the numeric fast path
    ("steps/images", (10**9, 64, 64), "f4", True, "15258.8 GiB"),
    ("steps/forces", (10**12, 2), "c8", False, "14901.2 GiB"),  # complex: the h5py slow path
])
def test_huge_declared_dataset_is_refused_before_reading(tmp_path, name, shape, dtype, gzip,
                                                         size):
    def fn(f):  # chunked and never written: a small file that declares a huge dataset
        del f[name]
        f.create_dataset(name, shape=shape, dtype=dtype, chunks=(1, *shape[1:]),
                         compression="gzip" if gzip else None)
    p = _written(tmp_path, fn)
    assert os.path.getsize(p) < 2**20
    want = rf"/{name} declares shape \({', '.join(map(str, shape))}\) \({size}\), more than "
    with pytest.raises(InputError, match=want + "the 2 GiB"):
        L.read_interaction(p)


def test_memory_error_while_reading_is_an_input_error(tmp_path, monkeypatch):
    p = _written(tmp_path)

    def no_memory(*a):
        raise MemoryError("Unable to allocate 1.5 GiB for an array")

    monkeypatch.setattr(L, "_read_numeric", no_memory)
    with pytest.raises(InputError, match="a.h5: not enough memory to read it"):
        L.read_interaction(p)


def test_log_locked_by_a_writer_is_not_called_corrupt(tmp_path, monkeypatch):
    """HDF5 locks a file open for writing; a reader in another process is refused (in this
    process h5py would share the open file instead)."""
    import subprocess
    import sys

    monkeypatch.delenv("HDF5_USE_FILE_LOCKING", raising=False)  # "FALSE" turns locks off
    p = _written(tmp_path)
    hold = ("import sys, time, h5py; f = h5py.File(sys.argv[1], 'a', locking=True); "
            "print('open', flush=True); time.sleep(60)")
    child = subprocess.Popen([sys.executable, "-c", hold, p], stdout=subprocess.PIPE, text=True,
                             env={k: v for k, v in os.environ.items()
                                  if k != "HDF5_USE_FILE_LOCKING"})
    try:
        assert child.stdout.readline().strip() == "open"
        with pytest.raises(InputError, match=r"a.h5: locked by another process \(still being "
                                             r"written\?\)") as e:
            L.read_interaction(p)
        assert "corrupt" not in str(e.value)
    finally:
        child.kill()
        child.wait()
    assert L.read_interaction(p).mass == pytest.approx(0.3)  # the file was intact


def _dataset(name, fn):
    def change(f):
        v = fn(f[name][()])
        del f[name]
        f[name] = v
    return change


@pytest.mark.parametrize("fn, msg", [
    (_dataset("steps/forces", lambda v: v > 0.5), "/steps/forces has dtype bool, expected real "
     "numbers"),
    (_dataset("steps/forces", lambda v: v.astype("c8")), "/steps/forces has dtype complex64, "
     "expected real numbers"),
    (lambda f: f["object"].attrs.__setitem__("friction", True), "/object.friction has dtype "
     "bool, expected a real number"),
    (lambda f: f["object"].attrs.__setitem__("mass", 0.3 + 0j), "/object.mass has dtype "
     "complex128, expected a real number"),
    (lambda f: f["cameras/view0"].attrs.__setitem__("height", np.True_), "/cameras/view0.height "
     "has dtype bool"),
    (lambda f: f["object"].attrs.__setitem__("mass", "0.3"), r"/object.mass is not numeric "
     r"\(dtype <U3\)"),
])
def test_bool_complex_and_text_values_of_numeric_fields_are_refused(tmp_path, fn, msg):
    import warnings

    p = _written(tmp_path, fn)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no ComplexWarning on the way
        with pytest.raises(InputError, match="a.h5: " + msg):
            L.read_interaction(p)


def test_integer_values_of_numeric_fields_are_read(tmp_path):
    p = _written(tmp_path, lambda f: (
        _dataset("steps/forces", lambda v: np.ones(v.shape, np.int16))(f),
        f["object"].attrs.__setitem__("friction", np.int64(1)),
        f["cameras/view0"].attrs.__setitem__("height", np.uint16(120))))
    b = L.read_interaction(p)
    assert b.friction == 1.0 and b.cameras["view0"].height == 120
    assert b.forces.dtype == np.float32 and (b.forces == 1).all()
    with pytest.raises(InputError, match="interaction: /object.mass has dtype bool"):
        L.validate_interaction(_inter()._replace(mass=True))


@pytest.mark.parametrize("mass, ok", [
    (L.MASS_RANGE[0], True), (L.MASS_RANGE[1], True), (float("nan"), True),  # NaN: unknown
    (1e30, False), (300.0, False), (0.0005, False),  # 300: grams in a kg field
])
def test_logged_mass_must_be_physical(tmp_path, mass, ok):
    from vtcm_jax.io import priors

    assert L.MASS_RANGE is priors.MASS_RANGE  # one range for priors and logs
    p = _written(tmp_path, lambda f: f["object"].attrs.__setitem__("mass", mass))
    msg = rf"a.h5: /object.mass = {mass:g} kg is outside \[0.001, 100\] kg"
    if ok:
        assert L.read_interaction(p).mass == pytest.approx(mass, nan_ok=True)
        return
    with pytest.raises(InputError, match=msg.replace("+", r"\+")):
        L.read_interaction(p)
    with pytest.raises(InputError, match="/object.mass = "):  # nor written
        L.write_interaction(str(tmp_path / "b.h5"), _inter()._replace(mass=mass))


@pytest.mark.parametrize("ver, msg", [
    (6.5, "schema_version 6.5 is not an integer"),
    ("6", r"schema_version '6' is not an integer \(a string\)"),
    (np.bytes_(b"6"), r"schema_version b'6' is not an integer \(a string\)"),
    (True, r"schema_version True is not an integer \(a bool\)"),
    (np.nan, "schema_version nan is not an integer"),
    (np.array([6, 6]), r"schema_version \[6, 6\] is not an integer"),
    (99, "schema_version 99 is not supported"),
])
def test_schema_version_must_be_a_readable_integer(tmp_path, ver, msg):
    p = _written(tmp_path, lambda f: f.attrs.__setitem__("schema_version", ver))
    with pytest.raises(InputError, match="a.h5: " + msg):
        L.read_interaction(p)


@pytest.mark.parametrize("ver", [6, np.int32(6), np.uint8(6), np.int64([6]), 6.0,
                                 np.float32(6.0)])
def test_schema_version_of_any_integer_type_is_read(tmp_path, ver):
    p = _written(tmp_path, lambda f: f.attrs.__setitem__("schema_version", ver))
    assert L.read_interaction(p).steps == 7
