"""Per-cloud EMS baseline in NumPy + SciPy, written as a user would (Liu et al. 2022 reference
style): ``scipy.optimize.least_squares`` (bounded trust-region reflective, finite-difference
Jacobian) for the M-step, same model as vtcm_jax.shape's default (yaw + translation with the
table prior ``tz = table_z + az``, METHOD.md A2), same E-step, sigma^2 update, duality switch,
PCA initialisation, rescaling and stopping rule. Float64, one cloud at a time.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

EPS_MIN, EPS_MAX = 0.1, 2.0
SQ2 = np.sqrt(2.0)


def _yaw(th):
    c, s = np.cos(th), np.sin(th)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _radial(x, p, z_table):
    """Radial distances of world points x [N, 3]; p = (e1, e2, ax, ay, az, yaw, tx, ty)."""
    e1, e2, ax, ay, az, yaw, tx, ty = p
    t = np.array([tx, ty, z_table + az])
    xc = (x - t) @ _yaw(yaw)
    u = np.maximum(np.abs(xc / np.array([ax, ay, az])), 1e-12)
    f = (u[:, 0] ** (2 / e2) + u[:, 1] ** (2 / e2)) ** (e2 / e1) + u[:, 2] ** (2 / e1)
    return np.linalg.norm(xc, axis=1) * np.abs(1.0 - f ** (-e1 / 2))


def fit_ems_scipy(points, *, outlier_ratio=0.1, table_z=0.0, max_iters=20, max_switches=3,
                  max_nfev=10, rel_tol=1e-3):
    """Fit one cloud ``[N, 3]`` (m). Returns dict(beta [5], yaw, translation [3], sigma2, iters)."""
    x = np.asarray(points, dtype=np.float64)
    centre = x.mean(0)
    s = 10.0 / np.max(np.abs(x - centre))
    xs = (x - centre) * s
    zt = (table_z - centre[2]) * s
    cov = np.cov(xs[:, :2].T)
    yaw0 = 0.5 * np.arctan2(2 * cov[0, 1], cov[0, 0] - cov[1, 1])
    loc = xs @ _yaw(yaw0)
    a0 = np.median(np.abs(loc), axis=0)
    a0[2] = 0.5 * (xs[:, 2].max() - zt)
    vol = np.prod(loc.max(0) - loc.min(0))
    p = np.array([1.0, 1.0, *np.maximum(a0, 1e-2), yaw0, 0.0, 0.0])
    sigma2 = vol ** (1 / 3) / 10
    w0, p0 = outlier_ratio, 1.0 / vol
    lb = [EPS_MIN, EPS_MIN, 1e-3, 1e-3, 1e-3, -np.inf, -np.inf, -np.inf]
    ub = [EPS_MAX, EPS_MAX, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf]

    def solve(p_init, w):
        fun = lambda q: np.sqrt(w) * _radial(xs, q, zt)
        r = least_squares(fun, np.clip(p_init, np.array(lb) + 1e-9, np.array(ub) - 1e-9),
                          bounds=(lb, ub), method="trf", max_nfev=max_nfev)
        return r.x, 2 * r.cost

    cost_prev, switches, it = np.inf, 0, 0
    for it in range(1, max_iters + 1):  # the reference is a Python loop per cloud
        d = _radial(xs, p, zt)
        c = (2 * np.pi * sigma2) ** -1.5
        g = np.exp(-d**2 / (2 * sigma2))
        w = g / (g + w0 * p0 / ((1 - w0) * c))
        p, cost = solve(p, w)
        rel = (cost_prev - cost) / max(cost, 1e-30)
        tried = False
        if it > 1 and switches < max_switches and rel < 0.1:
            tried = True
            switches += 1
            e1, e2, ax, ay, az, yaw, tx, ty = p
            if 0.6 < ax / ay < 1.4:  # duality about the vertical axis
                k = (1 - SQ2) * e2 + SQ2 if e2 <= 1 else (SQ2 / 2 - 1) * e2 + 2 - SQ2 / 2
                m = k * min(ax, ay)
                cand = np.array([e1, np.clip(2 - e2, EPS_MIN, EPS_MAX), m, m, az, yaw + np.pi / 4,
                                 tx, ty])
                pc, cc = solve(cand, w)
                if cc < cost and cc < cost_prev:
                    p, cost = pc, cc
        d = _radial(xs, p, zt)
        sigma2 = max(np.sum(w * d**2) / (3 * np.sum(w)), 1e-10)
        rel = (cost_prev - cost) / max(cost, 1e-30)
        cost_prev = cost
        if cost / np.sum(w) < 1e-8:
            break
        if it >= 5 and (switches >= max_switches or not tried) and abs(rel) < rel_tol:
            break
    e1, e2, ax, ay, az, yaw, tx, ty = p
    t = np.array([tx, ty, zt + az]) / s + centre
    return dict(beta=np.array([e1, e2, ax / s, ay / s, az / s]), yaw=yaw, translation=t,
                sigma2=sigma2 / s**2, iterations=it)
