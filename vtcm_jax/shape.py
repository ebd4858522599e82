"""Superquadric recovery from a point cloud by EMS (Liu, Wu, Ruan & Chirikjian 2022), batched.

METHOD.md Sec. 2. Each point is an outlier with probability ``w0`` (uniform density ``p0 = 1/V``
over the PCA bounding box, A7 default) or an inlier with Gaussian noise around the surface. The
radial distance (A3 default) replaces the nearest-point distance. Every EM iteration is

* E-step: inlier posteriors ``p_i`` from the radial distances ``d_i`` and ``sigma^2``;
* M-step: a few warm-started iterations on the weighted radial least squares
  ``J = sum_i p_i d_i^2`` (A4 default: no area term) over unconstrained parameters: exponents via
  a sigmoid onto (0.1, 2), semi-axes via exp, yaw (or ZYX Euler angles) and a translation.
  ``mstep="lm"`` (default): Levenberg-Marquardt with a forward-mode Jacobian, the least-squares
  solver METHOD.md names; ``mstep="lbfgs"``: ``optax.lbfgs`` on J. At equal accuracy LM needs far
  fewer evaluations (3 iterations per M-step against about 10 L-BFGS steps; 5x faster here);
* ``sigma^2 = sum p d^2 / (3 sum p)``;
* the similarity switch when the relative cost decrease falls under 0.1: axis-mismatch and
  duality candidates, ranked by their cost, all optimised at once (vmap) and the first in rank
  order that beats both the current and the previous cost is accepted.

The cloud is centred and rescaled (largest coordinate 10) before fitting and the result is mapped
back to metres in the world frame: ``world point = rotation @ canonical point + translation``.

Pose models (A2). ``pose="yaw"`` (default): the superquadric z-axis is vertical and only yaw and
the translation are fitted. ``pose="6dof"``: full ZYX Euler rotation. Table prior (project
convention: objects rest on the table plane z = ``table_z``, their centre at z = az): with
``table=True`` the centre height is tied to ``table_z + az``, which fixes the unseen bottom of a
cloud seen from above; ``table="auto"`` (default) applies it per cloud when the cloud sits on the
plane (no more than 5 % of its points lie below it by more than 10 % of its height, and its lowest
point is within half its height of it). The table prior only applies to the yaw model.

Stopping (A6): fixed budgets (``max_iters`` EM iterations, ``max_switches`` switches) with a
per-cloud ``done`` mask inside one ``lax.while_loop``; a cloud stops when its mean weighted squared
distance is below ``cost_tol``, or when (after 5 iterations, switches used up) its relative cost
decrease is below ``rel_tol`` or its largest parameter change is below ``param_tol``. ``rel_tol``
defaults to 1e-3 rather than the reference's 0.1: a few more cheap iterations buy accuracy.

Initialisation: PCA of the rescaled cloud (yaw model: of its horizontal spread) for the rotation,
each semi-axis the median |coordinate| along its axis, ``sigma^2 = V^(1/3)/10``
(reference; the yaw model starts at ``V^(1/3)/100``, see ``_init``).
With the table prior, az starts at half the 90th percentile of the heights above the plane: the
top of a cloud seen from above, robust to a few outliers above the object. (Starting at 0.75 x
the median height was 1.5x too tall on clouds that are mostly top face, and locked prisms into
an ``eps1 = 2`` bicone; starting too tall can also lock the radial distance into a box twice the
height.)
Multi-start (project choice): EM runs from each ``starts`` pair of initial exponents (default
``(1, 1)``, the reference's ellipsoid, and ``(0.2, 0.2)``, a box), vmapped, and the run with the
highest mixture log-likelihood wins. One start from the ellipsoid can lock prisms into an
``eps1 = 2`` bicone or a 0.2 m blow-up (an octagonal prism of the paper30 set did); semi-axes are
also capped at 3x the cloud's extent.

Batching: :func:`fit_superquadrics` vmaps one jitted program over padded, masked clouds; the
capacity is padded to the next power of two so that a new cloud size in the same bucket does not
recompile.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vtcm_jax import superquadric as sq
from vtcm_jax.errors import InputError

SCALE_TO = 10.0  # largest centred coordinate after rescaling (EMS reference)
MIN_POINTS = 10
_MIN_CAPACITY = 64
AZ_INIT = (0.5, 0.9)  # table prior: az starts at AZ_INIT[0] x this quantile of the heights
# semi-axes at most 3x the largest centred coordinate (rescaled to 10): a partial view never
# hides more than that, and the cap stops a degenerate start from running off to infinity
_LOG_A_MAX = float(np.log(3.0 * SCALE_TO))


class SuperquadricFit(NamedTuple):
    """A fitted superquadric; leaves carry a leading batch axis ``[B]`` from the batched fit.

    ``world point = rotation @ canonical point + translation`` (m); canonical ``ax >= ay``.
    """

    eps1: jax.Array  # [...] exponent of the vertical profile
    eps2: jax.Array  # [...] exponent of the horizontal cross-section
    scale: jax.Array  # [..., 3] semi-axes (ax, ay, az), m
    rotation: jax.Array  # [..., 3, 3] object-to-world rotation
    translation: jax.Array  # [..., 3] centre in the world frame, m
    sigma2: jax.Array  # [...] inlier noise variance, m^2
    inlier_fraction: jax.Array  # [...] mean inlier posterior over the valid points
    iterations: jax.Array  # [...] int32, EM iterations run
    switches: jax.Array  # [...] int32, similarity switches tried

    @property
    def beta(self) -> jax.Array:
        """``(eps1, eps2, ax, ay, az)``, ``[..., 5]``."""
        return jnp.concatenate([self.eps1[..., None], self.eps2[..., None], self.scale], -1)

    @property
    def yaw(self) -> jax.Array:
        """Yaw of the object x-axis about world z, rad, ``[...]``."""
        return jnp.arctan2(self.rotation[..., 1, 0], self.rotation[..., 0, 0])


class _Options(NamedTuple):  # static configuration (hashable)
    pose: str
    table: str  # "on", "off", "auto"
    max_iters: int
    max_switches: int
    inner_steps: int
    switch_steps: int
    mstep: str  # "lm" or "lbfgs"
    starts: tuple  # initial (eps1, eps2) pairs, one EM run each (best mixture likelihood wins)


class _Carry(NamedTuple):
    theta: jax.Array  # [11] unconstrained parameters
    sigma2: jax.Array  # []
    cost_prev: jax.Array  # [] J of the previous iteration
    it: jax.Array  # [] int32
    switches: jax.Array  # [] int32
    done: jax.Array  # [] bool


# ----------------------------------------------------------------------------- parameters
# theta = (logit e1, logit e2, log ax, log ay, log az, rz, ry, rx, tx, ty, tz); R = Rz Ry Rx.
def _euler_zyx(rz, ry, rx):
    cz, sz, cy, sy = jnp.cos(rz), jnp.sin(rz), jnp.cos(ry), jnp.sin(ry)
    cx, sx = jnp.cos(rx), jnp.sin(rx)
    return jnp.stack([
        jnp.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx]),
        jnp.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx]),
        jnp.stack([-sy, cy * sx, cy * cx]),
    ])


def _matrix_to_euler(R):
    ry = -jnp.arcsin(jnp.clip(R[2, 0], -1.0, 1.0))
    rz = jnp.arctan2(R[1, 0], R[0, 0])
    rx = jnp.arctan2(R[2, 1], R[2, 2])
    return rz, ry, rx


def _eps_to_logit(e):
    u = (jnp.clip(e, sq.EPS_MIN + 1e-3, sq.EPS_MAX - 1e-3) - sq.EPS_MIN) / (sq.EPS_MAX - sq.EPS_MIN)
    return jnp.log(u) - jnp.log1p(-u)


def _decode(theta, opts: _Options, table_on, z_table):
    """theta [11] -> (beta [5], R [3, 3], t [3]) in rescaled units."""
    e = sq.EPS_MIN + (sq.EPS_MAX - sq.EPS_MIN) * jax.nn.sigmoid(theta[0:2])
    a = jnp.exp(jnp.minimum(theta[2:5], _LOG_A_MAX))
    if opts.pose == "yaw":
        R = sq.yaw_matrix(theta[5])
        t = theta[8:11].at[2].set(jnp.where(table_on, z_table + a[2], theta[10]))
    else:
        R = _euler_zyx(theta[5], theta[6], theta[7])
        t = theta[8:11]
    return jnp.concatenate([e, a]), R, t


def _encode(beta, R, t):
    rz, ry, rx = _matrix_to_euler(R)
    return jnp.concatenate([_eps_to_logit(beta[0:2]), jnp.log(beta[2:5]),
                            jnp.stack([rz, ry, rx]), t])


def _dist(theta, x, opts, table_on, z_table):
    """Radial distances ``[N]`` of the points ``x [N, 3]`` to the superquadric theta."""
    beta, R, t = _decode(theta, opts, table_on, z_table)
    xc = (x - t) @ R  # R^T (x - t) per row
    return jax.vmap(sq.radial_distance, (0, None))(xc, beta)


def _posterior(d2, sigma2, log_outlier):
    """Inlier posterior ``p_i`` (METHOD.md Sec. 2 E-step), computed as a logistic for stability.

    ``log_outlier = log(w0 p0 / (1 - w0))``; the Gaussian normaliser is ``(2 pi sigma^2)^(-3/2)``.
    """
    log_c = -1.5 * jnp.log(2.0 * jnp.pi * sigma2)
    return jax.nn.sigmoid(-d2 / (2.0 * sigma2) + log_c - log_outlier)


# ----------------------------------------------------------------------------- M-step
def _lbfgs(fun, theta0, steps: int):
    """``steps`` L-BFGS iterations (optax, zoom line search) on the scalar ``fun``."""
    opt = optax.lbfgs(memory_size=8)
    value_and_grad = optax.value_and_grad_from_state(fun)

    def body(_, c):
        theta, state = c
        value, grad = value_and_grad(theta, state=state)
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
        updates, state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=fun)
        new = optax.apply_updates(theta, updates)
        new = jnp.where(jnp.all(jnp.isfinite(new)), new, theta)
        return new, state

    theta, _ = jax.lax.fori_loop(0, steps, body, (theta0, opt.init(theta0)))
    return theta


def _levenberg_marquardt(res, theta0, steps: int):
    """``steps`` Levenberg-Marquardt iterations on ``sum(res(theta)^2)`` (METHOD.md Sec. 2: "1 to 3
    warm-started iterations of bounded trust-region or Levenberg-Marquardt least squares"; the
    bounds are in the parameter transforms). Forward-mode Jacobian ``[N, 11]``, Marquardt's
    diagonal scaling, a step is kept only when it lowers the cost."""
    eye = jnp.eye(theta0.shape[0], dtype=theta0.dtype)
    jac = jax.jacfwd(lambda th: (res(th), res(th)), has_aux=True)

    def body(_, c):
        theta, lam, cost = c
        J, r = jac(theta)
        J = jnp.where(jnp.isfinite(J), J, 0.0)
        H, g = J.T @ J, J.T @ r
        step = -jnp.linalg.solve(H + lam * jnp.diag(jnp.diag(H)) + 1e-9 * eye, g)
        new = theta + step
        new_cost = jnp.sum(res(new) ** 2)
        ok = jnp.isfinite(new_cost) & (new_cost < cost) & jnp.all(jnp.isfinite(new))
        lam = jnp.clip(jnp.where(ok, lam * 0.3, lam * 10.0), 1e-7, 1e7)
        return jnp.where(ok, new, theta), lam, jnp.where(ok, new_cost, cost)

    lam0 = jnp.asarray(1.0, theta0.dtype)  # cautious first step: the E-step weights are rough early
    theta, _, _ = jax.lax.fori_loop(0, steps, body, (theta0, lam0, jnp.sum(res(theta0) ** 2)))
    return theta


def _minimise(dist_fn, p, theta0, steps: int, method: str):
    """M-step: minimise ``J = sum_i p_i d_i^2`` over theta from ``theta0``."""
    if method == "lbfgs":
        return _lbfgs(lambda th: jnp.sum(p * dist_fn(th) ** 2), theta0, steps)
    sp = jnp.sqrt(p)
    return _levenberg_marquardt(lambda th: sp * dist_fn(th), theta0, steps)


# ----------------------------------------------------------------------------- switching
def _cycle(beta, R, shift: int):
    """Axis-mismatch permutation: frame columns (e1, e2, e3) -> (e2, e3, e1) (shift 1) or
    (e3, e1, e2) (shift 2), scales alike, exponents swapped."""
    perm = [(1, 2, 0), (2, 0, 1)][shift - 1]
    perm = jnp.array(perm)
    b = jnp.concatenate([beta[1::-1], beta[2:5][perm]])
    return b, R[:, perm]


def _duality(beta, R):
    """Duality candidate for a superquadric whose (x, y) pair spans the cross-section: rotate 45
    degrees about z, eps2 -> 2 - eps2, in-plane scales k(eps2) min(ax, ay)."""
    e2 = beta[1]
    s = sq.dual_scale(e2) * jnp.minimum(beta[2], beta[3])
    b = jnp.stack([beta[0], 2.0 - e2, s, s, beta[4]])
    return b, R @ sq.yaw_matrix(jnp.pi / 4)


def _ratio_ok(a, b):
    r = a / b
    return (r > 0.6) & (r < 1.4)


def _candidates(theta, opts, table_on, z_table):
    """Similar-shape candidates ``[C, 11]`` and their validity ``[C]`` (METHOD.md Sec. 2).

    6-DoF: the two axis-mismatch permutations and the three duality candidates (C = 5). Yaw model:
    only the duality about the vertical axis keeps the z-axis vertical (C = 1); the x/y swap is a
    symmetry there, not a candidate.
    """
    beta, R, t = _decode(theta, opts, table_on, z_table)
    a = beta[2:5]
    b, Rc = _duality(beta, R)
    cands, valid = [_encode(b, Rc, t)], [_ratio_ok(a[0], a[1])]
    if opts.pose == "6dof":
        for shift in (1, 2):  # axis mismatch
            b, Rc = _cycle(beta, R, shift)
            cands.append(_encode(b, Rc, t))
            valid.append(jnp.asarray(True))
        for shift, (i, j) in ((1, (1, 2)), (2, (0, 2))):  # duality of (y, z) and (x, z)
            bp, Rp = _cycle(beta, R, shift)
            b, Rc = _duality(bp, Rp)
            cands.append(_encode(b, Rc, t))
            valid.append(_ratio_ok(a[i], a[j]))
    return jnp.stack(cands), jnp.stack(valid)


# ----------------------------------------------------------------------------- one cloud
def _init(x, m, opts, table_z):
    """Rescale and initialise one cloud: returns (x_scaled, centre, scale, theta0 [S, 11] (one row
    per start), sigma2, log p0, table_on, z_table_scaled)."""
    w = m.astype(x.dtype)
    n = jnp.maximum(jnp.sum(w), 1.0)
    centre = jnp.sum(x * w[:, None], 0) / n
    xc = (x - centre) * w[:, None]
    s = SCALE_TO / jnp.maximum(jnp.max(jnp.abs(xc)), 1e-12)
    xs = xc * s
    z_table = (table_z - centre[2]) * s

    # table test on the scaled cloud (all masked-out rows are 0 and excluded)
    big = 1e9
    zmin = jnp.min(jnp.where(m, xs[:, 2], big))
    zmax = jnp.max(jnp.where(m, xs[:, 2], -big))
    h = jnp.maximum(zmax - zmin, 1e-6)
    below = jnp.sum(w * (xs[:, 2] < z_table - 0.1 * h)) / n
    on_table = (below <= 0.05) & (zmin <= z_table + 0.5 * h)
    if opts.pose != "yaw" or opts.table == "off":
        table_on = jnp.asarray(False)
    elif opts.table == "on":
        table_on = jnp.asarray(True)
    else:
        table_on = on_table

    cov = (xs * w[:, None]).T @ xs / n
    if opts.pose == "yaw":
        c2 = cov[:2, :2]
        yaw = 0.5 * jnp.arctan2(2.0 * c2[0, 1], c2[0, 0] - c2[1, 1])  # major axis of the xy spread
        R = sq.yaw_matrix(yaw)
    else:
        _, vecs = jnp.linalg.eigh(cov)
        R = vecs[:, ::-1]
        R = R.at[:, 2].set(jnp.cross(R[:, 0], R[:, 1]))  # right-handed
    local = xs @ R
    med = lambda v: _masked_median(jnp.abs(v), m)
    a0 = jnp.stack([med(local[:, 0]), med(local[:, 1]), med(local[:, 2])])
    lo = jnp.min(jnp.where(m[:, None], local, big), 0)
    hi = jnp.max(jnp.where(m[:, None], local, -big), 0)
    vol = jnp.prod(jnp.maximum(hi - lo, 1e-3))
    t0 = jnp.zeros(3, x.dtype)
    if opts.pose == "yaw":
        # on the table: centre at z_table + az, with az from the median height above the plane
        # (robust to outliers above the object, unlike the top of the cloud)
        az_t = jnp.maximum(AZ_INIT[0] * _masked_quantile(xs[:, 2] - z_table, m, AZ_INIT[1]), 1e-2)
        a0 = a0.at[2].set(jnp.where(table_on, az_t, a0[2]))
        t0 = t0.at[2].set(jnp.where(table_on, z_table + az_t, 0.0))
    a0 = jnp.maximum(a0, 1e-2)
    theta0 = jnp.stack([_encode(jnp.concatenate([jnp.asarray(e, x.dtype), a0]), R, t0)
                        for e in opts.starts])
    # reference: sigma^2 = V^(1/3) / 10. The yaw model's initial pose is much better (vertical
    # axis, centre height from the table), and a 10x smaller start keeps outliers above the object
    # from being absorbed in the first M-steps (measured on generated clouds; 6-DoF keeps /10)
    sigma2 = vol ** (1.0 / 3.0) / (100.0 if opts.pose == "yaw" else 10.0)
    return xs, centre, s, theta0, sigma2, -jnp.log(vol), table_on, z_table


def _masked_quantile(v, m, q: float):
    big = jnp.finfo(v.dtype).max
    srt = jnp.sort(jnp.where(m, v, big))
    k = jnp.floor(q * jnp.maximum(jnp.sum(m) - 1, 0)).astype(jnp.int32)
    return srt[k]


def _masked_median(v, m):
    return _masked_quantile(v, m, 0.5)


def _fit_one(x, m, w0, table_z, opts: _Options, rel_tol, cost_tol, param_tol):
    xs, centre, s, theta0, sigma2_0, log_p0, table_on, z_table = _init(x, m, opts, table_z)
    w = m.astype(xs.dtype)
    log_outlier = jnp.log(w0) + log_p0 - jnp.log1p(-w0)
    dist = lambda th: _dist(th, xs, opts, table_on, z_table)
    dist2 = lambda th: dist(th) ** 2

    def weighted_cost(th, p):
        return jnp.sum(p * dist2(th))

    def em_step(c: _Carry) -> _Carry:
        p = _posterior(dist2(c.theta), c.sigma2, log_outlier) * w
        fun = lambda th: weighted_cost(th, p)
        theta = _minimise(dist, p, c.theta, opts.inner_steps, opts.mstep)
        cost = fun(theta)

        rel = (c.cost_prev - cost) / jnp.maximum(cost, 1e-30)
        try_switch = (c.it > 0) & (c.switches < opts.max_switches) & (rel < 0.1)

        def switch(_):
            cands, valid = _candidates(theta, opts, table_on, z_table)
            c0 = jax.vmap(fun)(cands)
            order = jnp.argsort(jnp.where(valid, c0, jnp.inf))
            opt_c = jax.vmap(
                lambda th: _minimise(dist, p, th, opts.switch_steps, opts.mstep))(cands)
            cost_c = jax.vmap(fun)(opt_c)
            ok = valid & (cost_c < cost) & (cost_c < c.cost_prev) & jnp.isfinite(cost_c)
            ok_sorted = ok[order]
            pick = order[jnp.argmax(ok_sorted)]
            acc = jnp.any(ok)
            return jnp.where(acc, opt_c[pick], theta), jnp.where(acc, cost_c[pick], cost)

        theta_n, cost_n = jax.lax.cond(try_switch, switch, lambda _: (theta, cost), None)
        d2 = dist2(theta_n)
        sigma2 = jnp.maximum(jnp.sum(p * d2) / (3.0 * jnp.maximum(jnp.sum(p), 1e-12)), 1e-10)
        it = c.it + 1
        switches = c.switches + try_switch.astype(jnp.int32)
        rel_n = (c.cost_prev - cost_n) / jnp.maximum(cost_n, 1e-30)
        dtheta = jnp.max(jnp.abs(theta_n - c.theta))
        no_more = (switches >= opts.max_switches) | ~try_switch
        settled = (it >= 5) & no_more & ((jnp.abs(rel_n) < rel_tol) | (dtheta < param_tol))
        small = cost_n / jnp.maximum(jnp.sum(p), 1e-12) < cost_tol
        done = small | settled | (it >= opts.max_iters)
        new = _Carry(theta_n, sigma2, cost_n, it, switches, done)
        # a finished cloud keeps its state (the batched loop runs until every cloud is done)
        return jax.tree.map(lambda a, b: jnp.where(c.done, a, b), c, new)

    def run(th0):
        c0 = _Carry(th0, sigma2_0, jnp.asarray(jnp.inf, xs.dtype), jnp.asarray(0, jnp.int32),
                    jnp.asarray(0, jnp.int32), jnp.asarray(False))
        return jax.lax.while_loop(lambda c: ~c.done, em_step, c0)

    def loglik(c):  # the mixture's log-likelihood: comparable across starts
        d2 = dist2(c.theta)
        log_in = -d2 / (2.0 * c.sigma2) - 1.5 * jnp.log(2.0 * jnp.pi * c.sigma2)
        ll = jnp.logaddexp(log_in + jnp.log1p(-w0), jnp.log(w0) + log_p0)
        return jnp.where(jnp.all(jnp.isfinite(c.theta)), jnp.sum(w * ll), -jnp.inf)

    cs = jax.vmap(run)(theta0)
    c = jax.tree.map(lambda a: a[jnp.argmax(jax.vmap(loglik)(cs))], cs)

    beta, R, t = _decode(c.theta, opts, table_on, z_table)
    p = _posterior(dist2(c.theta), c.sigma2, log_outlier) * w
    inlier = jnp.sum(p) / jnp.maximum(jnp.sum(w), 1.0)
    # canonical ax >= ay: swap and turn the frame by pi/2 about its z-axis (a symmetry of the SQ)
    swap = beta[2] < beta[3]
    R = jnp.where(swap, R @ sq.yaw_matrix(jnp.pi / 2), R)
    a = jnp.where(swap, beta[jnp.array([3, 2, 4])], beta[2:5])
    if opts.pose == "yaw":  # the SQ is symmetric under yaw + pi: report yaw in (-pi/2, pi/2]
        yaw = jnp.arctan2(R[1, 0], R[0, 0])
        yaw = jnp.where(yaw > jnp.pi / 2, yaw - jnp.pi,
                        jnp.where(yaw <= -jnp.pi / 2, yaw + jnp.pi, yaw))
        R = sq.yaw_matrix(yaw)
    return SuperquadricFit(
        eps1=beta[0], eps2=beta[1], scale=a / s, rotation=R, translation=t / s + centre,
        sigma2=c.sigma2 / s**2, inlier_fraction=inlier, iterations=c.it, switches=c.switches)


@functools.partial(jax.jit, static_argnames=("opts",))
def _fit_batch(points, mask, w0, table_z, rel_tol, cost_tol, param_tol, opts: _Options):
    f = lambda x, m: _fit_one(x, m, w0, table_z, opts, rel_tol, cost_tol, param_tol)
    return jax.vmap(f)(points, mask)


# ----------------------------------------------------------------------------- public API
def capacity(n: int) -> int:
    """Padded capacity for ``n`` points: the next power of two, at least 64."""
    return max(_MIN_CAPACITY, 1 << max(int(n) - 1, 0).bit_length())


def _check_options(outlier_ratio, pose, table):
    w0 = float(outlier_ratio)
    if not (0.0 < w0 < 1.0) or not np.isfinite(w0):
        raise InputError(f"outlier_ratio: must be in (0, 1), got {outlier_ratio!r}")
    if pose not in ("yaw", "6dof"):
        raise InputError(f"pose: must be 'yaw' or '6dof', got {pose!r}")
    if table not in (True, False, "auto"):
        raise InputError(f"table: must be True, False or 'auto', got {table!r}")
    return w0, {True: "on", False: "off", "auto": "auto"}[table]


def batched_fitter(*, outlier_ratio: float = 0.1, pose: str = "yaw", table: bool | str = "auto",
                   table_z: float = 0.0, max_iters: int = 20, max_switches: int = 3,
                   mstep: str = "lm", inner_steps: int | None = None,
                   switch_steps: int | None = None,
                   rel_tol: float = 1e-3, cost_tol: float = 1e-8, param_tol: float = 1e-4,
                   starts=((1.0, 1.0), (0.2, 0.2))):
    """The batched fit as a jittable ``f(points [B, C, 3], mask [B, C]) -> SuperquadricFit`` on
    already padded, validated arrays (no host checks). Options as in :func:`fit_superquadrics`."""
    w0, table_s = _check_options(outlier_ratio, pose, table)
    if mstep not in ("lm", "lbfgs"):
        raise InputError(f"mstep: must be 'lm' or 'lbfgs', got {mstep!r}")
    if inner_steps is None:  # budgets per M-step: LM converges in far fewer iterations
        inner_steps = 3 if mstep == "lm" else 10
    if switch_steps is None:
        switch_steps = 5 if mstep == "lm" else 10
    opts = _Options(pose, table_s, int(max_iters), int(max_switches), int(inner_steps),
                    int(switch_steps), mstep,
                    tuple((float(a), float(b)) for a, b in starts))
    consts = tuple(jnp.asarray(v, jnp.float32) for v in (w0, table_z, rel_tol, cost_tol, param_tol))
    return lambda points, mask: _fit_batch(points, mask, *consts, opts=opts)


def fit_superquadrics(points, mask=None, *, outlier_ratio: float = 0.1, pose: str = "yaw",
                      table: bool | str = "auto", **options) -> SuperquadricFit:
    """Fit one superquadric per cloud, all clouds in one jitted, vmapped EMS program.

    Args:
      points: ``[B, N, 3]`` world coordinates, m (padded rows are ignored).
      mask: ``[B, N]`` bool, True for real points (default: all).
      outlier_ratio: prior outlier probability ``w0`` in (0, 1).
      pose: ``"yaw"`` (default, SQ z-axis vertical) or ``"6dof"`` (METHOD.md A2).
      table: tie the centre height to ``table_z + az`` (True), never (False), or per cloud when
        it rests on the plane (``"auto"``, default); yaw model only.
      options: ``table_z`` (m, default 0), ``mstep`` (``"lm"``, default: Levenberg-Marquardt, or
        ``"lbfgs"``: optax L-BFGS), fixed budgets ``max_iters`` (20), ``max_switches`` (3),
        ``inner_steps`` (M-step iterations: 3 for LM, 10 for L-BFGS), ``switch_steps`` (per
        candidate: 5 for LM, 10 for L-BFGS), and the stop
        tolerances ``rel_tol`` (1e-3), ``cost_tol`` (1e-8, mean weighted squared distance in the
        rescaled frame), ``param_tol`` (1e-4) (A6); ``starts``, initial ``(eps1, eps2)`` pairs
        (default ``((1, 1), (0.2, 0.2))``, best mixture likelihood wins).
    Returns a :class:`SuperquadricFit` whose leaves have a leading ``[B]`` axis.
    """
    fn = batched_fitter(outlier_ratio=outlier_ratio, pose=pose, table=table, **options)
    try:
        pts = np.asarray(points, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise InputError(f"points: not a numeric array ({e})") from None
    if pts.ndim != 3 or pts.shape[-1] != 3 or pts.shape[0] == 0:
        raise InputError(f"points: expected shape BxNx3, got {pts.shape}")
    msk = np.ones(pts.shape[:2], bool) if mask is None else np.asarray(mask, dtype=bool)
    if msk.shape != pts.shape[:2]:
        raise InputError(f"mask: expected shape {pts.shape[:2]}, got {msk.shape}")
    bad = msk & ~np.all(np.isfinite(pts), -1)
    if bad.any():
        raise InputError(f"points: cloud {int(np.argmax(bad.any(1)))} has NaN or infinite "
                         "coordinates under its mask")
    counts = msk.sum(1)
    if (counts < MIN_POINTS).any():
        i = int(np.argmax(counts < MIN_POINTS))
        raise InputError(f"points: cloud {i} has {int(counts[i])} valid points, "
                         f"need >= {MIN_POINTS}")
    cap = capacity(pts.shape[1])
    pts = np.where(msk[..., None], pts, 0.0)
    pts = np.pad(pts, ((0, 0), (0, cap - pts.shape[1]), (0, 0)))
    msk = np.pad(msk, ((0, 0), (0, cap - msk.shape[1])))
    return fn(jnp.asarray(pts), jnp.asarray(msk))


def fit_superquadric(points, *, outlier_ratio: float = 0.1, **kwargs) -> SuperquadricFit:
    """Fit one superquadric to one cloud ``points [N, 3]`` (m, world frame); see
    :func:`fit_superquadrics` for the options. Validates the cloud (:func:`vtcm_jax.pointcloud.
    validate_cloud`) and raises :class:`InputError` for a bad one."""
    from vtcm_jax.pointcloud import validate_cloud

    pts = validate_cloud(points, name="points")
    fit = fit_superquadrics(pts[None], None, outlier_ratio=outlier_ratio, **kwargs)
    return jax.tree.map(lambda a: a[0], fit)


def fit_to_dict(fit: SuperquadricFit) -> dict:
    """JSON-ready dict of one (unbatched) fit: floats and nested lists, m and rad."""
    f = jax.tree.map(np.asarray, fit)
    return {
        "eps1": float(f.eps1), "eps2": float(f.eps2), "scale": [float(v) for v in f.scale],
        "rotation": [[float(v) for v in row] for row in f.rotation],
        "translation": [float(v) for v in f.translation], "sigma2": float(f.sigma2),
        "inlier_fraction": float(f.inlier_fraction), "iterations": int(f.iterations),
        "switches": int(f.switches),
    }
