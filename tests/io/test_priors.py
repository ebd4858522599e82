"""Mass priors from files (vtcm_jax.io.priors): a CM-GP dataset is fitted with the model that
wrote it (its "model" field), checked against the closed forms after one object."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vtcm_jax import cmgp
from vtcm_jax.errors import InputError
from vtcm_jax.geometry.superquadric import canonical
from vtcm_jax.io.priors import load_prior, save_gp_dataset

X = np.array([1.0, 1.0, 0.05, 0.04, 0.03])  # one object of 0.9 kg


@pytest.mark.parametrize("model, want_mu", [
    (None, 0.5 + 0.4 / 2),  # calibrated: c = sigma_n^2 = A9's variance / 2 (hyperprior modes)
    ("calibrated", 0.5 + 0.4 / 2),
    ("learned-mean", 0.5 + 0.4 * 2 / 3),  # mean, c, sigma_n^2: a third of A9's variance each
])
def test_dataset_is_fitted_with_the_model_that_wrote_it(model, want_mu, tmp_path):
    x = np.asarray(canonical(X))  # the loop stores duality representatives
    path = str(tmp_path / "cmgp.json")
    save_gp_dataset(path, x[None], [0.9], extra={} if model is None else {"model": model})
    prior = load_prior(path, default_gp="unused")
    mu, var = prior.for_shapes(X[None])
    np.testing.assert_allclose(mu, [want_mu], rtol=1e-5)
    assert prior.describe()["model"] == (model or "calibrated")
    assert prior.describe()["kind"] == "cm" and len(prior.describe()["sha256"]) == 64


@pytest.mark.parametrize("model, lo, hi", [("density", 0.1, 0.8), ("robust-mean", 1.5, 3.0)])
def test_dataset_of_five_is_fitted_with_its_model(model, lo, hi, tmp_path):
    """"model": "density" gives the density-averaged CM-GP of the same data, "robust-mean" the
    fitted-mean one (5 objects: past MIN_FIT, so both differ from the calibrated GP)."""
    rng = np.random.default_rng(0)
    Xs = np.asarray(canonical(np.column_stack([rng.uniform(0.4, 1.4, (5, 2)),
                                               rng.uniform(0.03, 0.07, (5, 3))])))
    y = rng.uniform(lo, hi, 5)
    path = str(tmp_path / "cmgp.json")
    save_gp_dataset(path, Xs, y, extra={"model": model})
    mu, var = load_prior(path, default_gp="unused").for_shapes(Xs[:2])
    want = cmgp.predict(cmgp.fit(Xs, y, capacity=cmgp.CAPACITY, **cmgp.MODELS[model]), Xs[:2])
    np.testing.assert_allclose(np.stack([mu, var]), np.stack(want), rtol=1e-5)
    plain = cmgp.predict(cmgp.fit(Xs, y, capacity=cmgp.CAPACITY), Xs[:2])
    assert not np.allclose(mu, plain[0], rtol=1e-3)


@pytest.mark.parametrize("model", ["linear", ["calibrated"], 3])
def test_unknown_model_is_refused(model, tmp_path):
    path = tmp_path / "cmgp.json"
    path.write_text(json.dumps({"X": [X.tolist()], "y": [0.9], "model": model}))
    with pytest.raises(InputError, match="model must be one of " + ", ".join(cmgp.MODELS)):
        load_prior(str(path), default_gp="unused")
