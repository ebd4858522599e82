"""CM-GP against scikit-learn (float64, same hyper-parameters; fitted LML), masking, no-recompile,
the flat prior of an empty dataset (A9) and boundary validation."""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from vtcm_jax import cmgp
from vtcm_jax.errors import InputError

B = cmgp.Bounds()


def _data(n, seed=0):
    """Shapes and masses 'density x superquadric volume + noise', as the lifelong loop makes."""
    r = np.random.default_rng(seed)
    X = np.column_stack([r.uniform(0.3, 1.5, n), r.uniform(0.3, 1.5, n),
                         r.uniform(0.02, 0.08, (n, 3))])
    vol = 8 * X[:, 2] * X[:, 3] * X[:, 4] * (0.5 + 0.3 / (X[:, 0] + X[:, 1]))
    y = 400.0 * vol + r.normal(0.0, 0.03, n)
    return X, np.clip(y, 0.05, None)


def _sk_kernel(additive):
    c = ConstantKernel(1.0, B.amp)
    rbf = RBF(np.ones(5), B.length)
    return (c + rbf if additive else c * rbf) + WhiteKernel(0.1, B.noise)


def _standardise(X):
    return (X - X.mean(0)) / X.std(0)


def _sk(X, y, additive=False, restarts=0):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return GaussianProcessRegressor(_sk_kernel(additive), normalize_y=True,
                                        n_restarts_optimizer=restarts,
                                        random_state=0).fit(_standardise(X), y)


def _sk_params(g):
    """(c, l [5], noise) of scikit-learn's fitted kernel ((C * RBF or C + RBF) + White)."""
    k = g.kernel_
    return k.k1.k1.constant_value, k.k1.k2.length_scale, k.k2.noise_level


def _model64(X, y, capacity, additive):
    """A float64 model holding (X, y) with NumPy standardisation (no JAX fit involved)."""
    m = cmgp.empty(capacity, calibrated=False, additive=additive)
    n = X.shape[0]
    Xp = np.zeros((capacity, 5)); Xp[:n] = X  # noqa: E702
    yp = np.zeros(capacity); yp[:n] = y  # noqa: E702
    return m._replace(X=jnp.asarray(Xp), y=jnp.asarray(yp), mask=jnp.arange(capacity) < n,
                      x_mean=jnp.asarray(X.mean(0)), x_std=jnp.asarray(X.std(0)),
                      y_mean=jnp.asarray(y.mean()), y_std=jnp.asarray(y.std()))


@pytest.mark.parametrize("additive", [False, True])
def test_predict_and_lml_match_sklearn_float64(additive):
    X, y = _data(25)
    Xq, _ = _data(7, seed=1)
    g = _sk(X, y, additive)
    amp, length, noise = _sk_params(g)
    mu_sk, sd_sk = g.predict((Xq - X.mean(0)) / X.std(0), return_std=True)
    with jax.enable_x64(True):
        m = cmgp.with_params(_model64(X, y, 32, additive), amp=amp, length=length, noise=noise)
        assert m.X.dtype == jnp.float64
        mu, var = cmgp.predict(m, Xq, sigma_min=0.0, m_min=0.0)
        lml = float(cmgp.log_marginal_likelihood(m))
    np.testing.assert_allclose(mu, mu_sk, rtol=0, atol=1e-5)
    np.testing.assert_allclose(var, sd_sk**2, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(lml, g.log_marginal_likelihood_value_, rtol=1e-8)


def test_fitted_lml_within_one_percent_of_sklearn_optimum():
    X, y = _data(30)
    g = _sk(X, y, restarts=5)
    m = cmgp.fit(X, y, calibrated=False)  # float32, the plain A8 model
    theta = np.concatenate([[m.log_amp], m.log_length, [m.log_noise]]).astype(np.float64)
    ours_exact = g.log_marginal_likelihood(theta)  # our optimum, scored by sklearn in float64
    best = g.log_marginal_likelihood_value_
    assert abs(ours_exact - best) <= 0.01 * abs(best), (ours_exact, best)
    assert abs(float(cmgp.log_marginal_likelihood(m)) - ours_exact) <= 1e-3 * abs(best)
    # same standardisation as the reference
    np.testing.assert_allclose(m.x_mean, X.mean(0), rtol=1e-5)
    np.testing.assert_allclose(m.x_std, X.std(0), rtol=1e-4)
    np.testing.assert_allclose(m.y_mean, y.mean(), rtol=1e-5)
    # the natural-scale LML is the density of y in kg (change of variables)
    nat = float(cmgp.log_marginal_likelihood(m, natural=True))
    np.testing.assert_allclose(nat, float(cmgp.log_marginal_likelihood(m)) - 30 * np.log(y.std()),
                               rtol=1e-5)


def test_masked_padding_is_exact(rng):
    X, y = _data(12)
    Xq, _ = _data(5, seed=2)
    with jax.enable_x64(True):
        small = cmgp.with_params(_model64(X, y, 12, False), amp=2.0, length=[1, 2, 0.5, 1, 3],
                                 noise=0.01)
        big = cmgp.with_params(_model64(X, y, 40, False), amp=2.0, length=[1, 2, 0.5, 1, 3],
                               noise=0.01)
        # garbage in the padding must not matter
        big = big._replace(X=big.X.at[12:].set(rng.normal(size=(28, 5))),
                           y=big.y.at[12:].set(rng.uniform(1, 9, 28)))
        for a, b in zip(cmgp.predict(small, Xq), cmgp.predict(big, Xq), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(cmgp.log_marginal_likelihood(small),
                                   cmgp.log_marginal_likelihood(big), rtol=1e-12)


def test_add_refit_grows_without_recompiling():
    X, y = _data(6)
    m = cmgp.refit(cmgp.add(cmgp.fit(X[:2], y[:2]), X[2], y[2]))  # compiles each piece once
    cmgp.predict(m, X[:2])
    programs = (cmgp.api._refit, cmgp.api._add, cmgp.api._predict)
    sizes = tuple(f._cache_size() for f in programs)
    for i in range(3, 6):
        m = cmgp.refit(cmgp.add(m, X[i], y[i]))
        cmgp.predict(m, X[:2])
    assert (cmgp.api._refit._cache_size(), cmgp.api._add._cache_size(),
            cmgp.api._predict._cache_size()) == sizes
    assert int(m.n) == 6
    np.testing.assert_array_equal(np.asarray(m.X[:6], np.float32), X.astype(np.float32))
    # growing by add + refit lands on the same optimum as one fit of the whole set
    full = cmgp.fit(X, y)
    np.testing.assert_allclose(cmgp.log_marginal_likelihood(m),
                               cmgp.log_marginal_likelihood(full), rtol=1e-3, atol=1e-3)
    full_cap = cmgp.empty(3)
    full_cap = cmgp.add(cmgp.add(cmgp.add(full_cap, X[0], y[0]), X[1], y[1]), X[2], y[2])
    with pytest.raises(InputError, match="full"):
        cmgp.add(full_cap, X[3], y[3])


def test_empty_dataset_gives_flat_prior():
    Xq, _ = _data(4)
    for m in (cmgp.empty(16), cmgp.fit(np.zeros((0, 5)), np.zeros(0))):
        mu, var = cmgp.predict(m, Xq)
        np.testing.assert_allclose(mu, 0.5)
        np.testing.assert_allclose(var, 0.25**2)
        assert float(cmgp.log_marginal_likelihood(m)) == 0.0
    mu, var = cmgp.predict(cmgp.empty(16), Xq[0])
    assert mu.shape == () and float(mu) == 0.5


def test_variance_floor_and_log_mass_option():
    X, y = _data(10)
    m = cmgp.with_params(cmgp.fit(X, y, calibrated=False), amp=1.0, length=1.0, noise=1e-4)
    _, var = cmgp.predict(m, X[:3], sigma_min=0.05)
    assert np.all(np.asarray(var) >= 0.05**2 * (1 - 1e-6))
    # log-mass: log-normal moments of the GP fitted on log y (closed form)
    lm = m._replace(log_mass=jnp.asarray(True))
    lm = lm._replace(y_mean=jnp.mean(jnp.log(lm.y[:10])), y_std=jnp.std(jnp.log(lm.y[:10])))
    plain = m._replace(y=m.y.at[:10].set(jnp.log(m.y[:10])), y_mean=lm.y_mean, y_std=lm.y_std)
    Xq, _ = _data(4, seed=3)
    mu_l, var_l = cmgp.predict(plain, Xq, sigma_min=0.0, m_min=-1e9)
    mu, var = cmgp.predict(lm, Xq, sigma_min=0.0)
    np.testing.assert_allclose(mu, np.exp(mu_l + var_l / 2), rtol=1e-5)
    np.testing.assert_allclose(var, np.expm1(var_l) * np.exp(2 * mu_l + var_l), rtol=1e-4)
    assert np.all(np.asarray(mu) > 0)


def test_shared_length_option_ties_scales():
    X, y = _data(15)
    m = cmgp.fit(X, y, shared_length=True, calibrated=False)
    assert np.ptp(np.asarray(m.log_length)) == 0.0
    assert np.isfinite(float(cmgp.log_marginal_likelihood(m)))


_BOX = np.array([0.1, 0.1, 0.03, 0.02, 0.02])  # a valid shape row: exponents 0.1, semi-axes m


@pytest.mark.parametrize("X,y,msg", [
    (np.zeros((3, 4)), np.ones(3), "X: expected shape"),
    (np.tile(_BOX, (3, 1)), np.ones(2), "y: expected shape"),
    (np.full((2, 5), np.nan), np.ones(2), "X: contains NaN"),
    (np.tile(_BOX, (2, 1)), np.array([0.3, -0.1]), r"y \(masses, kg\) must be > 0, got -0.1"),
    (np.tile(_BOX, (2, 1)), np.array([300.0, 120.0]),  # grams: a confident, wrong prior
     r"y = 300 kg is outside \(0, 100\] kg \(is it in grams\?\)"),
    (np.r_[[_BOX], [[5.0, 1.0, 0.03, 0.02, 0.02]]], np.ones(2),
     r"X's exponents \(columns 1-2\) must be in \[0.1, 2\], got 5"),
    (np.r_[[_BOX], [[1.0, 1.0, -0.03, 0.02, 0.02]]], np.ones(2),
     r"X's semi-axes \(columns 3-5\) must be in \(0, 2\] m, got -0.03$"),
    (np.r_[[_BOX], [[1.0, 1.0, 30.0, 20.0, 20.0]]], np.ones(2), "in millimetres"),
    (np.tile(_BOX, (70, 1)), np.ones(70), "capacity"),
])
def test_fit_rejects_bad_input(X, y, msg):
    with pytest.raises(InputError, match=msg):
        cmgp.fit(X, y)


def test_predict_rejects_bad_input():
    m = cmgp.empty(8)
    with pytest.raises(InputError, match="Xq"):
        cmgp.predict(m, np.zeros((3, 4)))
    with pytest.raises(InputError, match="NaN"):
        cmgp.predict(m, np.full((1, 5), np.nan))
    with pytest.raises(InputError, match="Xq's semi-axes"):
        cmgp.predict(m, [1.0, 1.0, 0.0, 0.02, 0.02])
    with pytest.raises(InputError, match="x's exponents"):
        cmgp.add(m, [0.0, 1.0, 0.03, 0.02, 0.02], 0.3)
    cmgp.predict(m, [1.0, 1.0, 3.0, 0.02, 0.02])  # big but valid: far from the data, predicted


def test_one_object_keeps_default_hyperparameters_closed_form():
    """n = 1: targets scaled by the flat prior's 0.25 kg, c = 1, l = 1, sigma_n^2 = 0.1 kept."""
    x = np.array([1.0, 1.0, 0.05, 0.04, 0.03])
    m = cmgp.fit(x[None], np.array([0.7]), calibrated=False)
    mu, var = cmgp.predict(m, np.stack([x, x + np.array([0.0, 0.0, 10.0, 0.0, 0.0])]))
    np.testing.assert_allclose(mu, [0.7, 0.7], rtol=1e-6)
    near = 0.0625 * (1.0 - 1.0 / 1.1 + 0.1)  # s_y^2 (c - c^2 / (c + sigma_n^2) + sigma_n^2)
    np.testing.assert_allclose(var, [near, 0.0625 * 1.1], rtol=1e-5)


@functools.cache
def _set_table(name):
    """Canonical true shapes ``[n, 5]`` and masses ``[n]`` (kg) of a built-in object set."""
    from vtcm_jax.geometry.superquadric import canonical
    from vtcm_jax.sim.sets import load_objects

    objs = load_objects(name)
    X = np.asarray(canonical(jnp.asarray(np.stack([o.beta for o in objs]), jnp.float32)))
    return X, np.asarray([o.mass for o in objs])


def _z2(n, calibrated, set_name, trials=160, seed=0):
    """Mean z^2 of a held-out object's mass under GPs fitted on n other objects of a built-in
    set (random draws without replacement; vmapped over trials)."""
    rng = np.random.default_rng(seed)
    X_all, y_all = _set_table(set_name)
    cap = 4
    Xs, ys, Xq, yq = [], [], [], []
    for _ in range(trials):
        idx = rng.choice(len(y_all), n + 1, replace=False)
        Xs.append(np.pad(X_all[idx[:n]], ((0, cap - n), (0, 0))))
        ys.append(np.pad(y_all[idx[:n]], (0, cap - n)))
        Xq.append(X_all[idx[n]])
        yq.append(y_all[idx[n]])
    m0 = cmgp.empty(cap, calibrated=calibrated)
    mb = jax.tree.map(lambda a: jnp.broadcast_to(a, (trials,) + a.shape), m0)
    mb = mb._replace(X=jnp.asarray(np.stack(Xs), m0.X.dtype),
                     y=jnp.asarray(np.stack(ys), m0.y.dtype),
                     mask=jnp.broadcast_to(jnp.arange(cap) < n, (trials, cap)))
    mb = jax.vmap(cmgp.refit)(mb)
    mu, var = jax.vmap(cmgp.gp.predict)(mb, jnp.asarray(np.stack(Xq), m0.X.dtype))
    return float(np.mean((np.asarray(yq) - np.asarray(mu)) ** 2 / np.asarray(var)))


@pytest.mark.parametrize("set_name", ["paper30", "household"])
@pytest.mark.parametrize("n", [1, 2, 3])
def test_calibrated_gp_is_honest_at_small_n(n, set_name):
    """Fitted on 1-3 objects of a built-in set (neither set was made for the model), the GP's
    prediction of another object's mass has mean z^2 in [0.5, 2]."""
    z2 = _z2(n, calibrated=True, set_name=set_name)
    print(f"{set_name}, n = {n}: mean z^2 = {z2:.2f}")
    assert 0.5 <= z2 <= 2.0


def test_calibrated_gp_is_the_flat_prior_far_from_data():
    """The calibrated GP's prior is A9's flat prior: with no data, and far from the one object
    it has seen, it predicts N(0.5, 0.25^2); at the object it moves halfway to its mass
    (c = sigma_n^2 = 0.0625 / 2, the hyperprior's modes, closed form)."""
    x = np.array([1.0, 1.0, 0.05, 0.04, 0.03])
    far = np.array([0.1, 1.9, 0.5, 0.4, 0.002])
    mu, var = cmgp.predict(cmgp.empty(), far)
    np.testing.assert_allclose([mu, var], [0.5, 0.0625], rtol=1e-6)
    m = cmgp.fit(x[None], np.array([0.9]))
    mu, var = cmgp.predict(m, np.stack([x, far]))
    v = cmgp.PRIOR_VAR / 2
    # at x: k* = c, so mean 0.5 + c / (c + s_n^2) (0.9 - 0.5), variance c - c^2 / 2v + s_n^2
    np.testing.assert_allclose(mu, [0.5 + 0.5 * 0.4, 0.5], rtol=1e-5)
    np.testing.assert_allclose(var, [v - v / 2 + v, 2 * v], rtol=1e-4)


def test_learned_mean_moves_the_prior_toward_the_objects_seen():
    """``learn_mean``: before data N(0.5, 0.25^2); after one object (0.9 kg) it moves toward
    it, at the object by the mean's and shape's shares of the variance, far from it by the
    mean's alone (closed form: the mean prior's, c's and sigma_n^2's variances are
    v = 0.0625 / 3 each, the hyperprior's modes)."""
    x = np.array([1.0, 1.0, 0.05, 0.04, 0.03])
    far = np.array([0.1, 1.9, 0.5, 0.4, 0.002])
    m = cmgp.gp.empty(8, learn_mean=True)
    mu, var = cmgp.predict(m, far)
    np.testing.assert_allclose([mu, var], [0.5, 0.0625], rtol=1e-6)
    m = cmgp.gp.refit(cmgp.gp.add(m, x, 0.9))
    mu, var = cmgp.predict(m, np.stack([x, far]))
    v = cmgp.PRIOR_VAR / 3
    # K_y = 3v; at x k* = 2v (mean + shape), far k* = v (the mean alone);
    # mean 0.5 + k* / 3v (0.9 - 0.5), variance (prior 3v) - k*^2 / 3v
    np.testing.assert_allclose(mu, [0.5 + 0.4 * 2 / 3, 0.5 + 0.4 / 3], rtol=1e-5)
    np.testing.assert_allclose(var, [3 * v - 4 * v / 3, 3 * v - v / 3], rtol=1e-4)
    with pytest.raises(ValueError, match="learn_mean"):
        cmgp.gp.empty(8, learn_mean=True, log_mass=True)


def test_constant_mean_prior_matches_the_explicit_basis_function_form():
    """``learn_mean``: the constant mean with prior N(0.5, B), carried as a constant kernel
    term, equals Rasmussen & Williams (2006) eq. 2.41 in NumPy float64: the explicit posterior
    of the mean, beta = (B^-1 + h^T K^-1 h)^-1 (h^T K^-1 y + B^-1 b0), and the extra variance
    r^T (B^-1 + h^T K^-1 h)^-1 r, r = 1 - h^T K^-1 k*."""
    rng = np.random.default_rng(5)
    n, c, ell, s2 = 6, 0.03, 0.7, 0.01
    X = np.column_stack([rng.uniform(0.2, 1.8, (n, 2)), rng.uniform(0.02, 0.12, (n, 3))])
    y = rng.uniform(0.1, 0.9, n)
    Xq = np.column_stack([rng.uniform(0.2, 1.8, (4, 2)), rng.uniform(0.02, 0.12, (4, 3))])
    m = cmgp.gp.empty(8, learn_mean=True)
    for xi, yi in zip(X, y, strict=True):
        m = cmgp.gp.add(m, xi, yi)
    m = cmgp.gp.with_params(cmgp.gp.refit(m), amp=c, length=ell, noise=s2)
    mu, var = cmgp.predict(m, Xq)

    feat = lambda A: np.column_stack([A[:, :2], np.log(A[:, 2:])]) / cmgp.gp.FEATURE_SCALE
    k = lambda A, B: c * np.exp(-0.5 * ((feat(A)[:, None] - feat(B)[None]) ** 2).sum(-1) / ell**2)
    b0, B = cmgp.PRIOR_MEAN, cmgp.gp.LEARN_MEAN_SPLIT[0]
    Ky = k(X, X) + s2 * np.eye(n)
    Ks = k(X, Xq)
    Ki = np.linalg.inv(Ky)
    h = np.ones(n)
    A = 1.0 / B + h @ Ki @ h
    beta = (h @ Ki @ y + b0 / B) / A
    want_mu = beta + Ks.T @ Ki @ (y - beta)
    r = 1.0 - h @ Ki @ Ks
    want_var = c - np.einsum("ij,ik,kj->j", Ks, Ki, Ks) + r**2 / A + s2
    np.testing.assert_allclose(mu, want_mu, rtol=2e-4)
    np.testing.assert_allclose(var, want_var, rtol=2e-3)


def test_plain_gp_is_overconfident_at_one_object():
    """Negative control: the plain A8 model, fitted on one object, is far too confident."""
    assert _z2(1, calibrated=False, set_name="paper30") > 4.0


def _sq_volume(X):
    """Superquadric volume, closed form (Jaklic et al. 2000, eq. 2.60), SciPy's beta function."""
    from scipy.special import beta as B_

    e1, e2, a1, a2, a3 = X.T
    return 2 * a1 * a2 * a3 * e1 * e2 * B_(e1 / 2 + 1, e1) * B_(e2 / 2, e2 / 2)


def _gp_np(Xtr, t, Xq, mean, c, noise, mean_var=0.0):
    """NumPy float64 GP with a known mean (a constant mean of variance ``mean_var`` as a kernel
    term) and the calibrated model's features: (log evidence, predictive mean, variance)."""
    feat = lambda A: np.column_stack([A[:, :2], np.log(A[:, 2:])]) / cmgp.gp.FEATURE_SCALE
    k = lambda A, B: mean_var + c * np.exp(
        -0.5 * ((feat(A)[:, None] - feat(B)[None]) ** 2).sum(-1))
    Ky = k(Xtr, Xtr) + noise * np.eye(len(t))
    Ki = np.linalg.inv(Ky)
    r = t - mean
    lml = -0.5 * r @ Ki @ r - 0.5 * np.linalg.slogdet(Ky)[1] - 0.5 * len(t) * np.log(2 * np.pi)
    Ks = k(Xtr, Xq)
    mu = mean + Ks.T @ Ki @ r
    var = mean_var + c - np.einsum("ij,ik,kj->j", Ks, Ki, Ks) + noise
    return lml, mu, var


def test_density_average_matches_numpy_bayesian_model_average():
    """``density=True`` on 3 objects (hyper-parameters at their modes, n < MIN_FIT): the
    evidence weight and the mixture's moments equal a NumPy float64 reference built from the
    closed-form volume: the calibrated GP in kg and the GP of ln(m / V) with mean prior
    N(ln 500, 1) and LOG_HYPERPRIOR's modes, log-normal moments, even prior odds."""
    rng = np.random.default_rng(2)
    X = np.column_stack([rng.uniform(0.3, 1.5, (5, 2)), rng.uniform(0.03, 0.08, (5, 3))])
    y = 700.0 * _sq_volume(X) * np.exp(0.1 * rng.standard_normal(5))
    m = cmgp.fit(X[:3], y[:3], density=True, capacity=8)
    mu, var = cmgp.predict(m, X[3:])
    w = float(cmgp.density_weight(m))

    v = cmgp.PRIOR_VAR / 2
    la, ma, va = _gp_np(X[:3], y[:3], X[3:], 0.5, v, v)
    m0, s0 = cmgp.DENSITY_PRIOR
    t = np.log(y[:3]) - np.log(_sq_volume(X[:3]))
    ld, md, vd = _gp_np(X[:3], t, X[3:], m0, 0.5, 0.1, mean_var=s0**2)
    md = md + np.log(_sq_volume(X[3:]))
    ld -= np.sum(np.log(y[:3]))  # the density of ln m -> of m
    mean_d, var_d = np.exp(md + vd / 2), np.expm1(vd) * np.exp(2 * md + vd)
    want_w = 1 / (1 + np.exp(la - ld))
    want_mu = (1 - want_w) * ma + want_w * mean_d
    want_var = (1 - want_w) * va + want_w * var_d + want_w * (1 - want_w) * (ma - mean_d) ** 2
    np.testing.assert_allclose(w, want_w, rtol=2e-3, atol=1e-4)
    np.testing.assert_allclose(mu, want_mu, rtol=2e-3)
    np.testing.assert_allclose(var, want_var, rtol=5e-3)
    # before any object both GPs give A9's flat prior, so the average does too
    np.testing.assert_allclose(cmgp.predict(cmgp.empty(8, density=True), X[0]),
                               [0.5, 0.0625], rtol=1e-6)
    with pytest.raises(ValueError, match="density"):
        cmgp.gp.empty(8, density=True, learn_mean=True)


def test_density_average_learns_a_material_from_a_few_objects():
    """Objects of one material (700 kg/m^3, 5 % scatter; the prior's median is 500): after 8
    objects the evidence favours the density GP, its predictions of 16 new shapes are off by
    at most twice the scatter (RMS in ln), and its MSE is under a tenth of the shape-only
    GP's."""
    rng = np.random.default_rng(4)
    X = np.column_stack([rng.uniform(0.3, 1.7, (24, 2)), rng.uniform(0.02, 0.09, (24, 3))])
    y = 700.0 * _sq_volume(X) * np.exp(0.05 * rng.standard_normal(24))
    dens = cmgp.fit(X[:8], y[:8], density=True, capacity=8)  # shares the program above
    shape = cmgp.fit(X[:8], y[:8], capacity=8)
    mu_d, _ = cmgp.predict(dens, X[8:])
    mu_s, _ = cmgp.predict(shape, X[8:])
    assert float(cmgp.density_weight(dens)) > 0.9
    assert np.sqrt(np.mean(np.log(np.asarray(mu_d) / y[8:]) ** 2)) < 2 * 0.05
    assert np.mean((mu_d - y[8:]) ** 2) < 0.1 * np.mean((mu_s - y[8:]) ** 2)


def _robust_reference(m, X, y, Xq):
    """NumPy float64 reference of ``robust_mean=True`` at the model's fitted hyper-parameters:
    the mean's MAP under the t prior by a grid then SciPy's bounded search, and the predictive
    moments with its Laplace variance (Rasmussen & Williams 2006, eq. 2.42)."""
    from scipy.optimize import minimize_scalar

    centre, scale, dof = cmgp.gp.ROBUST_MEAN
    c, ls, noise = (np.exp(np.asarray(a, np.float64))
                    for a in (m.log_amp, m.log_length, m.log_noise))
    feat = lambda A: np.column_stack([A[:, :2], np.log(A[:, 2:])]) / cmgp.gp.FEATURE_SCALE / ls
    k = lambda A, B: c * np.exp(-0.5 * ((feat(A)[:, None] - feat(B)[None]) ** 2).sum(-1))
    Ki = np.linalg.inv(k(X, X) + noise * np.eye(len(y)))
    t0 = y - centre
    obj = lambda b: (0.5 * (t0 - b) @ Ki @ (t0 - b)
                     + 0.5 * (dof + 1) * np.log1p(b**2 / (dof * scale**2)))
    grid = np.linspace(-5.0, 5.0, 20001)
    b0 = grid[np.argmin([obj(b) for b in grid])]
    b = minimize_scalar(obj, bounds=(b0 - 1e-3, b0 + 1e-3), method="bounded",
                        options={"xatol": 1e-9}).x
    one = np.ones(len(y))
    A = one @ Ki @ one
    v = dof * scale**2
    curv = max((dof + 1) * (v - b**2) / (v + b**2) ** 2, 0.0)
    Ks = k(X, Xq)
    mu = centre + b + Ks.T @ Ki @ (t0 - b)
    var = c - np.einsum("ij,ik,kj->j", Ks, Ki, Ks) + noise + (1 - one @ Ki @ Ks) ** 2 / (A + curv)
    return b, mu, var


def test_robust_mean_matches_numpy_map_and_laplace_variance():
    """``robust_mean=True`` on 6 objects of 1.5-3 kg (far from A9's 0.5 kg): the fitted mean
    is the MAP of the NumPy reference's profiled posterior, and the predictive mean and variance
    at new shapes equal the reference's; before MIN_FIT objects the model is the calibrated one
    (A9's known mean)."""
    rng = np.random.default_rng(7)
    X = np.column_stack([rng.uniform(0.3, 1.5, (9, 2)), rng.uniform(0.03, 0.08, (9, 3))])
    y = rng.uniform(1.5, 3.0, 9)
    m = cmgp.fit(X[:6], y[:6], robust_mean=True, capacity=16)
    mu, var = cmgp.predict(m, X[6:])
    b, want_mu, want_var = _robust_reference(m, X[:6], y[:6], X[6:])
    np.testing.assert_allclose(float(m.y_mean) - cmgp.PRIOR_MEAN, b, rtol=2e-3, atol=1e-3)
    assert float(m.y_mean) > 1.4  # the data, not A9, set the mean
    np.testing.assert_allclose(mu, want_mu, rtol=2e-3)
    np.testing.assert_allclose(var, want_var, rtol=5e-3)
    few = cmgp.fit(X[:3], y[:3], robust_mean=True, capacity=16)
    np.testing.assert_allclose(cmgp.predict(few, X[6:]),
                               cmgp.predict(cmgp.fit(X[:3], y[:3], capacity=16), X[6:]),
                               rtol=1e-5)
    with pytest.raises(ValueError, match="robust_mean"):
        cmgp.gp.empty(8, robust_mean=True, density=True)


def test_robust_mean_learns_a_heavy_set_the_calibrated_gp_cannot():
    """Objects of 1.5-3 kg whose mass shape does not predict: after 8 objects the calibrated
    GP's predictions of 8 new shapes stay near A9's 0.5 kg, while the fitted mean's are within
    the set's own spread (MSE under twice its variance, and a fifth of the calibrated GP's),
    and not overconfident (mean z^2 under 3)."""
    rng = np.random.default_rng(8)
    X = np.column_stack([rng.uniform(0.3, 1.7, (16, 2)), rng.uniform(0.02, 0.09, (16, 3))])
    y = rng.uniform(1.5, 3.0, 16)
    rob = cmgp.fit(X[:8], y[:8], robust_mean=True, capacity=16)  # shares the program above
    cal = cmgp.fit(X[:8], y[:8], capacity=16)
    mu_r, var_r = map(np.asarray, cmgp.predict(rob, X[8:]))
    mu_c, _ = cmgp.predict(cal, X[8:])
    mse_r = np.mean((mu_r - y[8:]) ** 2)
    assert mse_r < 2 * 1.5**2 / 12
    assert mse_r < 0.2 * np.mean((np.asarray(mu_c) - y[8:]) ** 2)
    assert np.mean((mu_r - y[8:]) ** 2 / var_r) < 3.0


def _volume_reference(m, X, y, Xq):
    """NumPy float64 reference of ``volume_basis=True`` at the model's fitted hyper-parameters:
    the mean ``b + rho V`` (V in litres) at the MAP of the t prior on ``b`` and the Gaussian
    prior on ``rho`` (SciPy), the predictive moments with the coefficients' Laplace variance
    (Rasmussen & Williams 2006, eq. 2.42 with a prior), and the Laplace log evidence; with the
    log evidence by quadrature over ``(b, rho)`` beside it."""
    from scipy.optimize import minimize
    from scipy.special import gammaln

    centre, scale, dof = cmgp.gp.ROBUST_MEAN
    mu_r, sd_r = cmgp.gp.VOLUME_SLOPE_PRIOR
    c, ls, noise = (np.exp(np.asarray(a, np.float64))
                    for a in (m.log_amp, m.log_length, m.log_noise))
    feat = lambda A: np.column_stack([A[:, :2], np.log(A[:, 2:])]) / cmgp.gp.FEATURE_SCALE / ls
    k = lambda A, B: c * np.exp(-0.5 * ((feat(A)[:, None] - feat(B)[None]) ** 2).sum(-1))
    Ky = k(X, X) + noise * np.eye(len(y))
    Ki = np.linalg.inv(Ky)
    H = np.stack([np.ones(len(y)), 1e3 * _sq_volume(X)])
    Hq = np.stack([np.ones(len(Xq)), 1e3 * _sq_volume(Xq)])
    t0 = y - centre
    log_t = lambda b: (gammaln((dof + 1) / 2) - gammaln(dof / 2)
                       - 0.5 * np.log(dof * np.pi * scale**2)
                       - 0.5 * (dof + 1) * np.log1p(b**2 / (dof * scale**2)))
    log_n = lambda r: -0.5 * ((r - mu_r) / sd_r) ** 2 - 0.5 * np.log(2 * np.pi * sd_r**2)
    _, logdet = np.linalg.slogdet(Ky)
    lik = lambda beta: (-0.5 * (t0 - beta @ H) @ Ki @ (t0 - beta @ H) - 0.5 * logdet
                        - 0.5 * len(y) * np.log(2 * np.pi))
    post = lambda beta: lik(beta) + log_t(beta[0]) + log_n(beta[1])
    beta = minimize(lambda b: -post(b), np.linalg.solve(H @ Ki @ H.T, H @ Ki @ t0),
                    method="BFGS", options={"gtol": 1e-10}).x
    v = dof * scale**2
    curv = max((dof + 1) * (v - beta[0] ** 2) / (v + beta[0] ** 2) ** 2, 0.0)
    P = H @ Ki @ H.T + np.diag([curv, sd_r**-2])
    Ks = k(X, Xq)
    R = Hq - H @ Ki @ Ks
    mu = centre + beta @ Hq + Ks.T @ Ki @ (t0 - beta @ H)
    var = (c - np.einsum("ij,ik,kj->j", Ks, Ki, Ks) + noise
           + np.einsum("ij,ik,kj->j", R, np.linalg.inv(P), R))
    laplace = post(beta) + np.log(2 * np.pi) - 0.5 * np.linalg.slogdet(P)[1]
    # quadrature: +-8 posterior std around the MAP on a 401^2 grid
    sd = np.sqrt(np.diag(np.linalg.inv(P)))
    gb, gr = (np.linspace(b - 8 * s, b + 8 * s, 401) for b, s in zip(beta, sd, strict=True))
    grid = np.stack(np.meshgrid(gb, gr, indexing="ij"), -1).reshape(-1, 2)
    r = t0[None] - grid @ H  # [401^2, n] residuals
    lp = (-0.5 * np.einsum("gi,ij,gj->g", r, Ki, r) - 0.5 * logdet
          - 0.5 * len(y) * np.log(2 * np.pi) + log_t(grid[:, 0]) + log_n(grid[:, 1]))
    quad = lp.max() + np.log(np.exp(lp - lp.max()).sum() * (gb[1] - gb[0]) * (gr[1] - gr[0]))
    return beta, mu, var, laplace, quad


def test_volume_basis_matches_numpy_map_laplace_variance_and_evidence():
    """``volume_basis=True`` on 6 objects whose mass is 0.6 kg/L x volume: the fitted ``(b,
    rho)`` are the NumPy reference's MAP, the predictive moments at new shapes equal the
    reference's, and the Laplace log evidence (:func:`cmgp.gp._log_evidence`) equals the
    reference's and is within 0.05 nats of quadrature over the coefficients."""
    rng = np.random.default_rng(11)
    X = np.column_stack([rng.uniform(0.3, 1.5, (9, 2)), rng.uniform(0.03, 0.08, (9, 3))])
    y = 600.0 * _sq_volume(X) * np.exp(0.05 * rng.standard_normal(9))
    m = cmgp.fit(X[:6], y[:6], robust_mean=True, volume_basis=True, capacity=16)
    mu, var = cmgp.predict(m, X[6:])
    beta, want_mu, want_var, laplace, quad = _volume_reference(m, X[:6], y[:6], X[6:])
    np.testing.assert_allclose(float(m.y_mean) - cmgp.PRIOR_MEAN, beta[0], atol=2e-3)
    np.testing.assert_allclose(float(m.volume_slope), beta[1], rtol=5e-3)
    np.testing.assert_allclose(mu, want_mu, rtol=2e-3)
    np.testing.assert_allclose(var, want_var, rtol=1e-2)
    np.testing.assert_allclose(float(cmgp.gp._log_evidence(m)), laplace, atol=2e-2)
    assert abs(laplace - quad) < 0.05
    with pytest.raises(ValueError, match="volume_basis"):
        cmgp.gp.empty(8, volume_basis=True)


def test_volume_average_weighs_the_volume_model_by_evidence():
    """``volume_average=True`` on 10 objects: where mass is 0.5 kg/L x volume (5 % scatter) the
    volume model's weight exceeds 0.9 and the held-out MSE is under a fifth of the robust-mean
    GP's; where mass ignores volume (uniform 0.1-1 kg) the weight stays under 1/2. Before
    MIN_FIT objects the average is the calibrated GP."""
    rng = np.random.default_rng(12)
    X = np.column_stack([rng.uniform(0.3, 1.7, (20, 2)), rng.uniform(0.03, 0.09, (20, 3))])
    kw = dict(robust_mean=True, capacity=16)
    y = 500.0 * _sq_volume(X) * np.exp(0.05 * rng.standard_normal(20))
    avg = cmgp.fit(X[:10], y[:10], volume_average=True, **kw)
    rob = cmgp.fit(X[:10], y[:10], **kw)
    assert float(cmgp.density_weight(avg)) > 0.9
    mse = lambda g: np.mean((np.asarray(cmgp.predict(g, X[10:])[0]) - y[10:]) ** 2)
    assert mse(avg) < 0.2 * mse(rob)
    flat = cmgp.fit(X[:10], rng.uniform(0.1, 1.0, 10), volume_average=True, **kw)
    assert float(cmgp.density_weight(flat)) < 0.5
    few = cmgp.fit(X[:3], y[:3], volume_average=True, **kw)
    np.testing.assert_allclose(cmgp.predict(few, X[10:]),
                               cmgp.predict(cmgp.fit(X[:3], y[:3], capacity=16), X[10:]),
                               rtol=1e-5)
