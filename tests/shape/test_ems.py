"""vtcm_jax.shape (batched EMS): accuracy on generated partial clouds from the three initial views
and on clouds of the paper30 meshes, batched == per-cloud, the host's rounds == the one-program
fit, no recompilation within the size buckets, the subsample, bad inputs."""

from __future__ import annotations

import jax
import numpy as np
import pytest
import shapegen

from vtcm_jax import shape
from vtcm_jax.errors import InputError

N_SHAPES = 40


@pytest.fixture(scope="module")
def dataset():
    return shapegen.make_dataset(N_SHAPES, seed=20240611)


N_SHORT = 1700  # cloud 1 is padded: only its first N_SHORT points are valid, the rest garbage


@pytest.fixture(scope="module")
def batched(dataset):
    _, clouds = dataset
    pts, mask = clouds.copy(), np.ones(clouds.shape[:2], bool)
    pts[1, N_SHORT:] = 5.0  # far-off garbage under mask False must not matter
    mask[1, N_SHORT:] = False
    return jax.tree.map(np.asarray, shape.fit_superquadrics(pts, mask))


def test_accuracy_on_partial_views(dataset, batched):
    """Three views from above, ~2,000 points, 0.5-2 mm noise, 0-30 % outliers, eps in
    [0.15, 1.85], semi-axes 2-10 cm, random yaw, on the table; ONE batched call."""
    shapes, _ = dataset
    rel = []
    for i, s in enumerate(shapes):  # evaluation on the host
        d = shapegen.surface_distance(s["beta"], s["rotation"], s["translation"], batched.beta[i],
                                      batched.rotation[i], batched.translation[i], n=8000, seed=i)
        rel.append(d / np.linalg.norm(s["beta"][2:]))
    rel = np.asarray(rel)
    print(f"\nsurface distance / size over {N_SHAPES} shapes: median {100 * np.median(rel):.3f} %, "
          f"max {100 * rel.max():.3f} % (shape {int(rel.argmax())})")
    summary = f"median {100 * np.median(rel):.3f} %, max {100 * rel.max():.3f} %"
    assert np.median(rel) <= 0.001, summary
    assert rel.max() <= 0.05, summary
    # the fit reports sensible diagnostics
    assert np.all(batched.scale[:, 0] >= batched.scale[:, 1])
    np.testing.assert_allclose(batched.rotation[:, 2], [[0, 0, 1]] * N_SHAPES, atol=1e-6)
    out = np.array([s["outlier_frac"] for s in shapes])
    assert np.corrcoef(out, 1 - batched.inlier_fraction)[0, 1] > 0.8
    # EMS's sigma^2 = sum p d^2 / (3 sum p) is a third of the normal-direction variance: it tracks
    # the depth noise, it does not equal it
    noise = np.array([s["noise"] for s in shapes])
    assert np.corrcoef(noise, np.sqrt(batched.sigma2))[0, 1] > 0.8


PROGRAMS = (shape.fit._prepare, shape.fit._round, shape.fit._polish_finish)


def _compiled():
    return [f._cache_size() for f in PROGRAMS]


def test_batched_equals_per_cloud_and_no_recompile(dataset, batched):
    """Per-cloud fits equal the batched ones (cloud 1 also checks the padding mask)."""
    _, clouds = dataset
    singles = [shape.fit_superquadric(clouds[0]), shape.fit_superquadric(clouds[1][:N_SHORT])]
    n_compiled = _compiled()
    # a different cloud of another size in the same capacity bucket reuses the programs
    jax.block_until_ready(shape.fit_superquadric(clouds[2][:1900]))
    assert _compiled() == n_compiled
    for i, f in enumerate(singles):
        np.testing.assert_allclose(f.beta, batched.beta[i], rtol=2e-3, atol=1e-5)
        np.testing.assert_allclose(f.translation, batched.translation[i], atol=2e-5)
        np.testing.assert_allclose(f.rotation, batched.rotation[i], atol=2e-3)
        # float32 sums reassociate differently under vmap on some CPUs (AVX2 vs AVX-512): a fit
        # that meets its tolerance at the margin may stop one iteration apart
        assert abs(int(f.iterations) - int(batched.iterations[i])) <= 1


def test_no_recompile_for_new_values_of_a_batch(dataset):
    """The public batched fit: a second batch of the same shape with new values (the clouds
    moved on the table) compiles nothing; the one-program fitter neither."""
    _, clouds = dataset
    pts = clouds[4:8]
    a = jax.block_until_ready(shape.fit_superquadrics(pts))
    n_compiled = _compiled()
    b = jax.block_until_ready(shape.fit_superquadrics(pts + np.float32([0.01, -0.02, 0.0])))
    assert _compiled() == n_compiled
    np.testing.assert_allclose(b.translation, np.asarray(a.translation) + [0.01, -0.02, 0.0],
                               atol=1e-4)
    fit = jax.jit(shape.batched_fitter())
    mask = np.ones(pts.shape[:2], bool)
    jax.block_until_ready(fit(pts, mask))
    n = fit._cache_size()
    jax.block_until_ready(fit(pts + np.float32([0.01, -0.02, 0.0]), mask))
    assert fit._cache_size() == n


def test_uncompacted_rounds_run_in_the_batch_bucket_and_fit_alike(dataset, monkeypatch):
    """``compact=False`` (an accelerator's default) runs every round on the batch bucket's
    lanes and fits what the compacted rounds fit."""
    _, clouds = dataset
    pts = clouds[4:8]
    compacted = jax.tree.map(np.asarray, shape.fit_superquadrics(pts, compact=True))
    lanes, run = [], shape.fit._round
    monkeypatch.setattr(shape.fit, "_round",
                        lambda data, c, *a, **k: lanes.append(len(c.done)) or run(data, c, *a, **k))
    whole = jax.tree.map(np.asarray, shape.fit_superquadrics(pts, compact=False))
    assert len(lanes) >= 2 and set(lanes) == {4}
    np.testing.assert_allclose(whole.beta, compacted.beta, rtol=2e-3, atol=1e-5)
    np.testing.assert_allclose(whole.translation, compacted.translation, atol=2e-5)
    assert np.max(np.abs(whole.iterations - compacted.iterations)) <= 1
    with pytest.raises(InputError, match="compact"):
        shape.fit_superquadrics(pts, compact="sometimes")


def test_rounds_equal_one_program(dataset, batched):
    """The host's rounds (compaction between rounds, second start only where the first is
    poor, polish) compute what the one-program fitter does, every cloud running as long as the
    slowest."""
    _, clouds = dataset
    pts, mask = clouds[:6].copy(), np.ones(clouds[:6].shape[:2], bool)
    pts[1, N_SHORT:] = 5.0
    mask[1, N_SHORT:] = False
    one = jax.tree.map(np.asarray, jax.jit(shape.batched_fitter())(pts, mask))
    np.testing.assert_allclose(one.beta, batched.beta[:6], rtol=2e-3, atol=1e-5)
    np.testing.assert_allclose(one.translation, batched.translation[:6], atol=2e-5)
    # float32 reassociation (see test_batched_equals_per_cloud_and_no_recompile)
    assert np.max(np.abs(one.iterations - batched.iterations[:6])) <= 1


def test_second_start_only_where_poor(dataset):
    """The box start runs only on the clouds whose first fit is poor (``shape.ems.is_poor``)."""
    _, clouds = dataset
    opts, (w0, table_z, tol) = shape.fit.make_options(outlier_ratio=0.1, pose="yaw", table="auto")
    pts, mask = shape.fit._pack(clouds[:8], np.ones(clouds[:8].shape[:2], bool))
    _, ll, stats, ran = shape.fit._fit_rounds(pts, mask, w0, table_z, tol, opts, round_iters=4,
                                          max_points=shape.MAX_POINTS, polish_iters=2)
    assert ran[:, 0].all()
    np.testing.assert_array_equal(ran[:, 1], np.asarray(shape.ems.is_poor(stats[:, 0], opts)))
    assert not ran[:, 1].all()
    assert np.all(np.isfinite(ll[ran])) and np.all(ll[~ran] == -np.inf)


def test_subsample_is_deterministic_and_ignores_padding(dataset):
    from vtcm_jax.io.clouds import subsample

    _, clouds = dataset
    pts, mask = np.zeros((2, 2100, 3), np.float32), np.zeros((2, 2100), bool)
    pts[0, :2000], mask[0, :2000] = clouds[0], True
    pts[1, 100:2100:1], mask[1, 100:2100] = clouds[0], True  # same cloud behind 100 empty rows
    p, m = subsample(pts, mask, 512)
    assert p.shape == (2, 512, 3) and m.all()
    np.testing.assert_array_equal(p[0], p[1])
    assert len(np.unique(p[0], axis=0)) == 512
    p2, _ = subsample(pts[:1], mask[:1], 512)
    np.testing.assert_array_equal(p2[0], p[0])
    small, sm = subsample(pts[:, :300], mask[:, :300], 512)  # fewer points than n: all kept
    np.testing.assert_array_equal(small, pts[:, :300])
    np.testing.assert_array_equal(sm, mask[:, :300])


def test_accuracy_on_mesh_clouds():
    """Clouds of the 30 paper30 meshes (boxes, cylinders, prisms, everyday objects), as
    bench_shape.py and shape_accuracy.py's ``mesh`` set: the error includes what a superquadric
    cannot represent (a bottle's neck, a prism's edges); the fit before the subsample and rounds
    had median 0.26 % and max 4.2 % on these."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    import shape_accuracy

    truth, clouds = shape_accuracy.cloud_set("mesh")
    rel = shape_accuracy.errors(truth, shape.fit_superquadrics(clouds))
    summary = f"median {100 * np.median(rel):.3f} %, max {100 * rel.max():.3f} %"
    print(f"\nmesh clouds: {summary}")
    assert np.median(rel) <= 0.003, summary
    assert rel.max() <= 0.05, summary


def test_six_dof_recovers_tilted_shapes():
    """pose="6dof" (METHOD.md A2 option, full candidate set) on whole-surface clouds of tilted
    superquadrics, isotropic 1 mm noise, 10 % outliers."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    shapes, clouds = [], []
    for _ in range(4):
        s = shapegen.random_shape(rng)
        s["rotation"] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
        s["translation"] = rng.uniform(-0.1, 0.1, 3) + [0.0, 0.0, 0.3]
        shapes.append(s)
        clouds.append(shapegen.full_cloud(s, rng, n_points=1000))
    f = jax.tree.map(np.asarray, shape.fit_superquadrics(np.stack(clouds), pose="6dof"))
    rel = [shapegen.surface_distance(s["beta"], s["rotation"], s["translation"], f.beta[i],
                                     f.rotation[i], f.translation[i], n=6000)
           / np.linalg.norm(s["beta"][2:]) for i, s in enumerate(shapes)]
    print(f"\n6-DoF surface distance / size: {np.round(100 * np.asarray(rel), 3)} %")
    assert np.median(rel) < 0.005 and max(rel) < 0.05
    np.testing.assert_allclose(np.einsum("bij,bkj->bik", f.rotation, f.rotation),
                               np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-5)


@pytest.mark.parametrize("points, match", [
    (np.zeros((0, 3)), "empty"), (np.ones((5, 3)), "need at least 10"),
    (np.full((30, 3), np.nan), "finite"), (np.zeros((30, 2)), "N x 3"),
    (np.c_[np.random.default_rng(0).normal(size=(30, 2)), np.zeros(30)], "plane"),
    (np.linspace(0, 1, 30)[:, None] * np.ones(3), "line"),
])
def test_bad_clouds_raise(points, match):
    with pytest.raises(InputError, match=match):
        shape.fit_superquadric(points)


def test_bad_options_and_batches_raise(dataset):
    _, clouds = dataset
    with pytest.raises(InputError, match="outlier_ratio"):
        shape.fit_superquadric(clouds[0], outlier_ratio=1.5)
    with pytest.raises(InputError, match="pose"):
        shape.fit_superquadric(clouds[0], pose="4dof")
    mask = np.ones(clouds[:2].shape[:2], bool)
    mask[1, 5:] = False
    with pytest.raises(InputError, match="cloud 1 has 5 valid points"):
        shape.fit_superquadrics(clouds[:2], mask)
    bad = clouds[:2].copy()
    bad[0, 3] = np.nan
    with pytest.raises(InputError, match="cloud 0 has NaN"):
        shape.fit_superquadrics(bad)
    with pytest.raises(InputError, match="BxNx3"):
        shape.fit_superquadrics(clouds[0])
    # degenerate clouds under the mask (the single-cloud call's rank test, batched): one point
    # repeated, integer coordinates in metres (all 0), a line, a plane
    line = np.linspace(0, 0.05, clouds.shape[1])[:, None] * [1.0, 0.5, 0.2]
    flat = clouds[1].copy()
    flat[:, 2] = 0.02
    for cloud, what, b in ((np.zeros_like(clouds[0]) + 0.02, "coincide", 1),
                           (clouds[0].astype(int), "coincide", 1), (line, "lie on a line", 1),
                           (flat, "lie on a plane", 1)):
        with pytest.raises(InputError, match=f"cloud {b}: all points {what}"):
            shape.fit_superquadrics(np.stack([clouds[0], cloud]))
    # (padding is not counted: the `batched` fixture's cloud 1 is padded with garbage, masked)


def test_nan_rows_are_dropped_with_a_warning(dataset, batched):
    _, clouds = dataset
    pts = clouds[3].copy()
    pts[:7] = np.nan
    with pytest.warns(UserWarning, match="dropped 7"):
        f = shape.fit_superquadric(pts)
    np.testing.assert_allclose(f.scale, batched.scale[3], rtol=0.02)
