"""Surprise rule (A20 forms, threshold, first object always added) against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from vtcm_jax import cmgp
from vtcm_jax.errors import InputError
from vtcm_jax.loop import surprise


def test_mahalanobis_closed_form_and_nll_identity():
    mu_h = np.array([0.5, 0.8, 0.2, 0.45])
    mu_0, var_0 = np.array([0.5, 0.5, 0.4, 0.5]), np.array([0.0625, 0.09, 0.01, 0.0025])
    s = np.asarray(surprise.surprise(mu_h, mu_0, var_0))
    np.testing.assert_allclose(s, [0.0, 1.0, 4.0, 1.0], rtol=1e-6, atol=1e-7)
    # equals 2 (NLL - 1/2 log 2 pi sigma0^2) with the NLL from SciPy
    nll = -norm.logpdf(mu_h, mu_0, np.sqrt(var_0))
    np.testing.assert_allclose(s, 2 * (nll - 0.5 * np.log(2 * np.pi * var_0)), rtol=1e-5,
                               atol=1e-6)
    np.testing.assert_allclose(surprise.surprise(mu_h, mu_0, var_0, form="nll"), nll, rtol=1e-5)


def test_literal_form_cannot_reach_threshold_for_plausible_masses():
    # A20: (0.07..1 kg differences)^2 * variances < 1 kg^2 stays below alpha = 1
    mu_h, mu_0 = np.linspace(0.07, 1.0, 5), np.full(5, 0.5)
    lit = np.asarray(surprise.surprise(mu_h, mu_0, 0.5, form="literal"))
    np.testing.assert_allclose(lit, (mu_h - 0.5) ** 2 * 0.5, rtol=1e-5)
    assert np.all(lit < surprise.ALPHA)


def test_threshold_and_first_object():
    add = np.asarray(surprise.should_add(np.array([0.99, 1.0, 3.0, 0.0]), np.array([5, 5, 5, 0]),
                                         alpha=1.0))
    assert add.tolist() == [False, True, True, True]
    assert float(surprise.data_fraction(add)) == 0.75
    a = surprise.ALPHA  # the default threshold: at it, added; just below, not
    at = np.asarray(surprise.should_add(np.array([0.99 * a, a]), np.array([5, 5])))
    assert at.tolist() == [False, True]
    assert float(surprise.data_fraction(np.zeros(0, bool))) == 0.0
    warm = np.asarray(surprise.should_add(np.zeros(3), np.array([0, 3, 4]), warmup=4))
    assert warm.tolist() == [True, True, False]
    with pytest.raises(InputError, match="form"):
        surprise.surprise(0.1, 0.2, 0.3, form="kl")


def test_update_adds_first_then_only_surprising_objects():
    beta = np.array([1.0, 1.0, 0.05, 0.04, 0.03])
    m = cmgp.empty(8, calibrated=False)  # the plain A8 GP: only its first is always added
    m, s0, a0 = surprise.update(m, beta, 0.5)  # prior mean: zero surprise, added anyway (A9)
    assert a0 and float(s0) == 0.0 and int(m.n) == 1
    mu, var = cmgp.predict(m, beta)
    # the same shape and mass again is unsurprising and leaves the dataset alone
    m2, s1, a1 = surprise.update(m, beta, float(mu))
    assert not a1 and int(m2.n) == 1
    # a mass 3 sigma away is surprising
    m3, s2, a2 = surprise.update(m, beta, float(mu) + 3 * float(np.sqrt(var)))
    assert a2 and int(m3.n) == 2
    np.testing.assert_allclose(s2, 9.0, rtol=1e-4)


def test_bayesian_surprise_is_the_kl_divergence_numerically():
    """KL(N(mu_H, var_H) || N(mu_0, var_0)) against quadrature of p log(p / q) (SciPy)."""
    from scipy.integrate import quad

    cases = [(0.5, 0.01, 0.5, 0.0625), (0.9, 0.002, 0.4, 0.01), (0.3, 0.05, 0.3, 0.05)]
    for mu_h, var_h, mu_0, var_0 in cases:
        p, q = norm(mu_h, np.sqrt(var_h)), norm(mu_0, np.sqrt(var_0))
        kl, _ = quad(lambda x, p=p, q=q: p.pdf(x) * (p.logpdf(x) - q.logpdf(x)),
                     mu_h - 12 * np.sqrt(var_h), mu_h + 12 * np.sqrt(var_h))
        got = float(surprise.surprise(mu_h, mu_0, var_0, form="bayesian", var_h=var_h))
        assert got == pytest.approx(kl, rel=1e-4, abs=1e-6)
    # a vague prior that the push sharpened is surprising although its mean was right
    assert float(surprise.surprise(0.5, 0.5, 0.0625, form="bayesian", var_h=0.0004)) > 1.0
    with pytest.raises(InputError, match="var_h"):
        surprise.surprise(0.5, 0.5, 0.0625, form="bayesian")


def test_calibrated_loop_adds_its_first_min_fit_objects_then_by_surprise():
    """The lifelong loop's learn step with a calibrated CM-GP (the default robust-mean; every
    calibrated model shares ``cmgp.warmup``'s rule): its first MIN_FIT (4) objects join the
    surprise GP even when unsurprising (the filter returns the prior mean), after which an
    unsurprising object does not; the plain A8 GP adds only its first (A9)."""
    import jax
    import jax.numpy as jnp

    from vtcm_jax.loop import lifelong

    learn = jax.jit(lifelong.learn, static_argnames=("config",))
    predict = jax.jit(cmgp.gp.predict)

    rng = np.random.default_rng(3)
    betas = jnp.asarray(np.column_stack([rng.uniform(0.4, 1.4, (6, 2)),
                                         rng.uniform(0.03, 0.07, (6, 3))]), jnp.float32)
    gt = jnp.full(6, 0.3)
    for model, want in (("robust-mean", [True] * 4 + [False] * 2),
                        ("plain", [True] + [False] * 5)):
        cfg = lifelong.LoopConfig(capacity=8, gp_steps=5, cm_gp=model)
        state, added = lifelong.init_state(cfg), []
        for i in range(6):
            mean0, var0 = predict(state.gp_surprise, betas[i])
            state, row = learn(state, betas, i, mean0, var0, mean0, 1e-4, gt, 0.5, config=cfg)
            added.append(bool(row["added"]))
        assert added == want, (model, added)
        assert int(state.gp_all.n) == 6 and int(state.gp_surprise.n) == sum(want)
