"""CM-GP fit and predict times against scikit-learn at dataset sizes n (capacity 64).

    python benchmarks/bench_cmgp.py                 # n = 10, 30, 64 (+ batch of 32 on GPU)
    python benchmarks/bench_cmgp.py --sizes 10 30 --batch 0 --quick

Fit: ours is L-BFGS (30 iterations) from 9 starts vmapped (restart grid + warm start), on the
fixed-capacity masked buffers; scikit-learn is ``GaussianProcessRegressor(C * RBF(ARD) + White,
normalize_y=True, n_restarts_optimizer=8)`` (9 L-BFGS-B starts) on the same standardised data and
bounds. Both LMLs are recorded (ours scored by scikit-learn in float64). Predict: 256 query
shapes, mean and variance. ``--batch B`` also times one vmapped refit of B datasets of size n
(the lifelong loop over many objects), against B sequential scikit-learn fits (extrapolated
from one).
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from harness import Bench  # noqa: E402

from vtcm_jax import cmgp  # noqa: E402


def _data(n, seed):
    r = np.random.default_rng(seed)
    X = np.column_stack([r.uniform(0.3, 1.5, n), r.uniform(0.3, 1.5, n),
                         r.uniform(0.02, 0.08, (n, 3))])
    vol = 8 * X[:, 2] * X[:, 3] * X[:, 4] * (0.5 + 0.3 / (X[:, 0] + X[:, 1]))
    return X, np.clip(400.0 * vol + r.normal(0.0, 0.03, n), 0.05, None)


def _padded(X, y, capacity=cmgp.CAPACITY):
    m = cmgp.empty(capacity)
    for i in range(X.shape[0]):
        m = cmgp.add(m, X[i], y[i])
    return m


def _sklearn(Xs, y, restarts):
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    b = cmgp.DEFAULT_BOUNDS
    k = ConstantKernel(1.0, b.amp) * RBF(np.ones(5), b.length) + WhiteKernel(0.1, b.noise)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return GaussianProcessRegressor(k, normalize_y=True, n_restarts_optimizer=restarts,
                                        random_state=0).fit(Xs, y)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 30, 64])
    ap.add_argument("--batch", type=int, default=None,
                    help="datasets in the vmapped refit (0: off; default 32 on GPU, 0 on CPU, "
                         "where the batched while loops of L-BFGS are slow)")
    ap.add_argument("--queries", type=int, default=256)
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    a = ap.parse_args(argv)
    reps = 2 if a.quick else 5
    if a.batch is None:
        a.batch = 0 if jax.default_backend() == "cpu" else 32
    b = Bench("cmgp")
    Xq, _ = _data(a.queries, seed=99)
    for n in a.sizes:
        X, y = _data(n, seed=n)
        m0 = _padded(X, y)
        c_fit, r_fit = b.time_jax(lambda m: cmgp.refit(m), m0, repeats=reps)
        m = cmgp.refit(m0)
        c_pred, r_pred = b.time_jax(cmgp.gp.predict, m, jnp.asarray(Xq, jnp.float32),
                                    repeats=reps)
        Xs = (X - X.mean(0)) / X.std(0)
        sk_fit = b.time_host(_sklearn, Xs, y, 8, repeats=max(1, reps // 2))
        g = _sklearn(Xs, y, 8)
        Xqs = (Xq - X.mean(0)) / X.std(0)
        sk_pred = b.time_host(functools.partial(g.predict, return_std=True), Xqs, repeats=reps)
        theta = np.concatenate([[m.log_amp], m.log_length, [m.log_noise]]).astype(np.float64)
        lml_ours = float(g.log_marginal_likelihood(theta))
        lml_sk = float(g.log_marginal_likelihood_value_)
        b.record(n=n, fit_compile_s=c_fit, fit_s=r_fit, sklearn_fit_s=sk_fit,
                 fit_speedup=sk_fit / r_fit, predict_compile_s=c_pred, predict_s=r_pred,
                 sklearn_predict_s=sk_pred, queries=a.queries, lml_ours=lml_ours,
                 lml_sklearn=lml_sk, lml_rel_gap=(lml_sk - lml_ours) / abs(lml_sk))
        if a.batch:
            ms = [_padded(*_data(n, seed=1000 * n + i)) for i in range(a.batch)]
            mb = jax.tree.map(lambda *l: jnp.stack(l), *ms)
            c_b, r_b = b.time_jax(jax.vmap(lambda m: cmgp.refit(m)), mb, repeats=max(1, reps // 2))
            b.record(n=n, batch=a.batch, batch_fit_compile_s=c_b, batch_fit_s=r_b,
                     fits_per_s=a.batch / r_b, sklearn_fits_per_s=1.0 / sk_fit)
    b.save()


if __name__ == "__main__":
    main()
