"""The host boundary of shape perception: validated, batched EMS fits driven in rounds.

Cost (:func:`fit_superquadrics`). The cloud is prepared whole (centre, scale, table test, PCA
initialisation); EM then runs on a random subsample of :data:`MAX_POINTS` points
(:func:`vtcm_jax.io.clouds.subsample`, deterministic), and the winning run is polished by
:data:`POLISH_ITERS` EM iterations on the whole cloud, with one more similarity switch allowed
(:func:`vtcm_jax.shape.ems.polish_finish`): the subsample finds the basin, the whole cloud the
noise-limited optimum (benchmarks/README.md has the accuracy against the size). EM runs in rounds
of :data:`ROUND_ITERS`
iterations driven from the host: a round runs only the unfinished runs, packed into the smallest
batch bucket that holds them, so a finished cloud stops costing and the batch does not wait for its
slowest cloud; a poor first start queues the cloud's second start into the next round. Inside a
round, a similarity switch's candidates are optimised only in an iteration where some cloud tries a
valid one. Compiled programs: prepare and polish+finish per (batch bucket, cloud capacity), a round
per (round bucket, subsample capacity); capacities are powers of two from 64
(:func:`vtcm_jax.util.padding.capacity`),
batch buckets powers of two, round buckets the batch bucket over powers of 4 (on a CPU; on an
accelerator every round runs in the batch bucket, ``compact``).
:func:`batched_fitter` is the same fit as one jittable program (every cloud runs as long as the
slowest), for use inside other jitted code.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from vtcm_jax.errors import InputError
from vtcm_jax.io.clouds import RANK_PROBLEMS, rank_codes, subsample, validate_cloud
from vtcm_jax.shape.ems import (
    MAX_POINTS,
    MIN_POINTS,
    N_STATS,
    POLISH_ITERS,
    ROUND_ITERS,
    Options,
    SuperquadricFit,
    em_round,
    fit_batch,
    is_poor,
    pick_best,
    polish_finish,
    prepare,
    start_carry,
)
from vtcm_jax.util import ahead, compile_cache
from vtcm_jax.util.padding import capacity, next_pow2

# the compiled programs of the host-driven fit (stored for later CLI processes: util.compile_cache)
_prepare = compile_cache.jit(prepare, static_argnames=("opts",))
_round = compile_cache.jit(em_round, static_argnames=("opts",))
_polish_finish = compile_cache.jit(polish_finish, static_argnames=("opts", "polish_iters"))


def _take(tree, idx):
    return jax.tree.map(lambda a: a[idx], tree)


def _put(tree, idx, values):
    for field, a in zip(tree, values, strict=True):
        field[idx] = a


def _round_bucket(n: int, top: int) -> int:
    """A round's batch bucket: the smallest of ``top / 4^k`` (at least 1) that holds ``n``
    jobs. Steps of 4 rather than 2 halve the programs a batch compiles; the rounds they pad are
    its last, small ones."""
    s = top
    while s // 4 >= max(n, 1):
        s //= 4
    return max(s, n)


def _run_round(data, state, active, n_iters, w0, tol, opts, top, warm=None, compact=True):
    """One round of the ``active`` jobs (packed into the smallest round bucket, or into ``top``
    unless ``compact``; the padding lanes done); returns (their new states, log-likelihoods,
    statistics), unpadded, on the host. ``warm``: bucket -> the :func:`_warm_rounds` run of its
    program, waited for here."""
    n = active.size
    size = _round_bucket(n, top) if compact else top
    ahead.wait_ahead((warm or {}).pop(size, None))
    lanes = np.concatenate([active, np.full(size - n, active[0])])
    c = _take(state, lanes)
    c = c._replace(done=np.where(np.arange(lanes.size) < n, c.done, True))
    out = _round(_take(data, lanes // len(opts.starts)), c, n_iters, w0, tol, opts=opts)
    return jax.tree.map(lambda a: np.asarray(a)[:n], out)


def _warm_rounds(data, state, n_iters, w0, tol, opts, top) -> dict:
    """The round programs of the buckets below ``top`` (those a fit reaches as its clouds
    finish), compiled ahead (:mod:`vtcm_jax.util.ahead`) on lanes that are all done."""
    warm, s = {}, top // 4
    while s >= 1:
        key = ("em_round", s, data.xs.shape[1:], opts, n_iters)
        if ahead.ahead_wanted(key):  # copies: the caller's arrays change as the rounds run
            lanes = np.zeros(s, np.int64)
            c = _take(state, lanes)._replace(done=np.ones(s, bool))
            warm[s] = ahead.compile_ahead(key, functools.partial(
                _round, _take(data, lanes), c, n_iters, w0, tol, opts=opts))
        s //= 4
    return warm


def _fit_rounds(points, mask, w0, table_z, tol, opts: Options, *, round_iters: int,
                max_points, polish_iters: int, compact: bool = True):
    """The fit driven from the host in rounds of ``round_iters`` EM iterations.

    Every coarse run (cloud, start) is a job; a round runs the unfinished jobs, packed into the
    smallest round bucket that holds them, so that a finished cloud stops costing and the batch
    does not wait for its slowest cloud. A finished start whose fit is poor queues the cloud's
    next start into the following round. When every job is done, each cloud's best run is
    polished on its whole cloud and finished, in one call. ``compact=False`` runs every round
    in the batch bucket (one round program). Returns (fit [B], coarse
    log-likelihood [B, S], statistics [B, S, N_STATS], ran [B, S]).
    """
    B, nS = points.shape[0], len(opts.starts)
    Bb = next_pow2(B)
    if Bb > B:  # pad the batch with copies of its first cloud (their jobs never run)
        points = np.concatenate([points, np.repeat(points[:1], Bb - B, 0)])
        mask = np.concatenate([mask, np.repeat(mask[:1], Bb - B, 0)])
    cl, theta0, sigma2 = _prepare(jnp.asarray(points), jnp.asarray(mask), table_z, opts=opts)
    full = jax.tree.map(np.asarray, cl)
    coarse, polish = full, np.zeros(Bb, bool)
    if max_points is not None and points.shape[1] > max_points:
        xs, m = _pack(*subsample(full.xs, full.w > 0, max_points), max_points)
        coarse = full._replace(xs=xs, w=m.astype(full.w.dtype))
        polish = (full.w.sum(1) > max_points) & (np.arange(Bb) < B)
    # job j = (cloud j // nS, start j % nS), its EM state kept on the host between rounds
    jobs = jax.tree.map(np.array, start_carry(jnp.reshape(theta0, (Bb * nS, -1)),
                                               jnp.repeat(sigma2, nS),
                                               jnp.zeros(Bb * nS, bool), opts.max_iters))
    ll = np.full(Bb * nS, -np.inf, np.float32)
    stats = np.zeros((Bb * nS, N_STATS), np.float32)
    ran = np.zeros(Bb * nS, bool)
    shape2 = lambda a: a.reshape((Bb, nS) + a.shape[1:])
    warm = _warm_rounds(coarse, jobs, round_iters, w0, tol, opts, Bb) if compact else {}
    p_iters = polish_iters if polish.any() else 0
    key, warm_polish = ("polish_finish", Bb, full.xs.shape[1:], opts, p_iters), None
    if ahead.ahead_wanted(key):  # the finish too, on the starts as they are now
        best = pick_best(shape2(ll), jax.tree.map(shape2, jobs), shape2(ran))
        warm_polish = ahead.compile_ahead(key, functools.partial(
            _polish_finish, cl, best, jnp.asarray(polish), w0, tol, opts=opts,
            polish_iters=p_iters))
    active = np.arange(B) * nS
    ran[active] = True
    while active.size:  # rounds (a handful), not clouds
        c, ll_r, st_r = _run_round(coarse, jobs, active, round_iters, w0, tol, opts, Bb, warm,
                                   compact)
        _put(jobs, active, c)
        ll[active], stats[active] = ll_r, st_r
        fin = active[c.done]
        nxt = fin[fin % nS < nS - 1]
        if opts.second == "poor":
            nxt = nxt[np.asarray(is_poor(stats[nxt], opts))]
        ran[nxt + 1] = True
        active = np.concatenate([active[~c.done], nxt + 1])
    ahead.drop_ahead(warm.values())  # buckets this fit did not reach
    best = pick_best(shape2(ll), jax.tree.map(shape2, jobs), shape2(ran))
    ahead.wait_ahead(warm_polish)
    fit = _polish_finish(cl, best, jnp.asarray(polish), w0, tol, opts=opts,
                         polish_iters=p_iters)
    return (jax.tree.map(lambda a: a[:B], fit), shape2(ll)[:B], shape2(stats)[:B],
            shape2(ran)[:B])


# ----------------------------------------------------------------------------- public API
def check_options(outlier_ratio, pose, table, *, names=None):
    """Validate the fit's main options (raises :class:`InputError`); returns ``(w0, table
    mode)`` with the mode "on", "off" or "auto". ``names``: what the messages call each option
    (e.g. a CLI's ``{"outlier_ratio": "--outlier-ratio"}``; default the keyword)."""
    n = {"outlier_ratio": "outlier_ratio", "pose": "pose", "table": "table", **(names or {})}
    w0 = float(outlier_ratio)
    if not (0.0 < w0 < 1.0) or not np.isfinite(w0):
        raise InputError(f"{n['outlier_ratio']}: must be in (0, 1), got {outlier_ratio!r}")
    if pose not in ("yaw", "6dof"):
        raise InputError(f"{n['pose']}: must be 'yaw' or '6dof', got {pose!r}")
    if table not in (True, False, "auto"):
        raise InputError(f"{n['table']}: must be True, False or 'auto', got {table!r}")
    return w0, {True: "on", False: "off", "auto": "auto"}[table]


def make_options(*, outlier_ratio, pose, table, table_z=0.0, max_iters=20, max_switches=3,
                  mstep="lm", inner_steps=None, switch_steps=None, rel_tol=1e-3, cost_tol=1e-8,
                  param_tol=1e-4, starts=((1.0, 1.0), (0.2, 0.2)), second_start="poor"):
    """Checked fit options: ``(Options, (w0, table_z, (rel_tol, cost_tol, param_tol)))``, the
    static configuration and the tolerances as arrays (arguments as :func:`fit_superquadrics`;
    raises :class:`InputError`)."""
    w0, table_s = check_options(outlier_ratio, pose, table)
    if mstep not in ("lm", "lbfgs"):
        raise InputError(f"mstep: must be 'lm' or 'lbfgs', got {mstep!r}")
    if second_start not in ("poor", "always"):
        raise InputError(f"second_start: must be 'poor' or 'always', got {second_start!r}")
    if inner_steps is None:  # budgets per M-step: LM converges in far fewer iterations
        inner_steps = 3 if mstep == "lm" else 10
    if switch_steps is None:
        switch_steps = 5 if mstep == "lm" else 10
    opts = Options(pose, table_s, int(max_iters), int(max_switches), int(inner_steps),
                    int(switch_steps), mstep,
                    tuple((float(a), float(b)) for a, b in starts), second_start)
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    return opts, (f32(w0), f32(table_z), tuple(f32(v) for v in (rel_tol, cost_tol, param_tol)))


def batched_fitter(*, outlier_ratio: float = 0.1, pose: str = "yaw", table: bool | str = "auto",
                   max_points: int | None = MAX_POINTS, **options):
    """The batched fit as one pure, jittable ``f(points [B, C, 3], mask [B, C]) ->
    SuperquadricFit`` on already padded, validated arrays (no host checks), for use inside other
    jitted code (jit it yourself to call it alone). Same
    fit as :func:`fit_superquadrics` (the subsample is taken in the program), without its
    rounds: every cloud of the batch runs as long as the slowest. Options as there."""
    options = dict(options)
    polish_iters = int(options.pop("polish_iters", POLISH_ITERS))
    options.pop("round_iters", None)
    options.pop("compact", None)
    opts, (w0, table_z, tol) = make_options(outlier_ratio=outlier_ratio, pose=pose, table=table,
                                             **options)
    mp = None if max_points is None else int(max_points)
    return lambda points, mask: fit_batch(points, mask, w0, table_z, tol, opts=opts,
                                           max_points=mp, polish_iters=polish_iters)


def fit_superquadrics(points, mask=None, *, outlier_ratio: float = 0.1, pose: str = "yaw",
                      table: bool | str = "auto", max_points: int | None = MAX_POINTS,
                      **options) -> SuperquadricFit:
    """Fit one superquadric per cloud by batched EMS.

    Each cloud is randomly subsampled to at most ``max_points`` points
    (:func:`vtcm_jax.io.clouds.subsample`, deterministic), packed into the smallest capacity
    bucket that holds the largest (powers of two from 64), and fitted in rounds of a few EM
    iterations driven from the host: a round runs only the clouds still iterating, packed into
    the smallest batch bucket, so no cloud waits for the slowest; a second start runs only
    where the first one's fit is poor (see the module docstring). Three jitted programs (prepare,
    round, finish) are compiled per (batch bucket, capacity bucket).

    Args:
      points: ``[B, N, 3]`` world coordinates, m (padded rows are ignored).
      mask: ``[B, N]`` bool, True for real points (default: all).
      outlier_ratio: prior outlier probability ``w0`` in (0, 1).
      pose: ``"yaw"`` (default, SQ z-axis vertical) or ``"6dof"`` (METHOD.md A2).
      table: tie the centre height to ``table_z + az`` (True), never (False), or per cloud when
        it rests on the plane (``"auto"``, default); yaw model only.
      max_points: subsample size (default :data:`MAX_POINTS`); None fits every point.
      options: ``table_z`` (m, default 0), ``mstep`` (``"lm"``, default: Levenberg-Marquardt, or
        ``"lbfgs"``: optax L-BFGS), fixed budgets ``max_iters`` (20), ``max_switches`` (3),
        ``inner_steps`` (M-step iterations: 3 for LM, 10 for L-BFGS), ``switch_steps`` (per
        candidate: 5 for LM, 10 for L-BFGS), and the stop
        tolerances ``rel_tol`` (1e-3), ``cost_tol`` (1e-8, mean weighted squared distance in the
        rescaled frame), ``param_tol`` (1e-4) (A6); ``starts``, initial ``(eps1, eps2)`` pairs
        (default ``((1, 1), (0.2, 0.2))``, best mixture likelihood wins); ``second_start``
        (``"poor"``, default: a start runs only where the previous one's fit is poor, or
        ``"always"``); ``round_iters`` (EM iterations per round, default :data:`ROUND_ITERS`);
        ``compact`` (pack each round into the smallest round bucket: default ``"auto"``, only on a
        CPU, where a round costs in proportion to its lanes; on an accelerator it costs about the
        same at any bucket, and each further bucket is one more round program to trace and
        compile, about 3 s each on an H100: benchmarks/README.md).
    Returns a :class:`SuperquadricFit` whose leaves have a leading ``[B]`` axis; its
    ``translation`` is float64 (NumPy): each cloud is fitted about a reference point of its own
    (:func:`_reference_points`), added back in float64, so a cloud far from the origin keeps
    its shape and its centre's digits.
    """
    options = dict(options)
    round_iters = max(int(options.pop("round_iters", ROUND_ITERS)), 1)
    polish_iters = max(int(options.pop("polish_iters", POLISH_ITERS)), 0)
    compact = options.pop("compact", "auto")
    if compact not in (True, False, "auto"):
        raise InputError(f"compact: expected True, False or 'auto', got {compact!r}")
    if compact == "auto":
        compact = jax.default_backend() == "cpu"
    opts, (w0, table_z, tol) = make_options(outlier_ratio=outlier_ratio, pose=pose, table=table,
                                             **options)
    pts, msk = _checked_batch(points, mask)
    if max_points is not None and int(max_points) < MIN_POINTS:
        raise InputError(f"max_points: must be >= {MIN_POINTS}, got {max_points!r}")
    ref = _reference_points(pts, msk, opts, float(table_z))
    pts, msk = _pack(pts - ref[:, None], msk)
    if not np.isfinite(pts).all():
        i = int(np.argmax(~np.isfinite(pts).all((1, 2))))
        raise InputError(f"points: cloud {i} spans more than float32 can hold")
    fit = _fit_rounds(pts, msk, w0, table_z, tol, opts, round_iters=round_iters,
                      max_points=None if max_points is None else int(max_points),
                      polish_iters=polish_iters, compact=compact)[0]
    return fit._replace(translation=np.asarray(fit.translation, np.float64) + ref)


def _reference_points(pts, msk, opts: Options, table_z: float) -> np.ndarray:
    """Per cloud, the point ``[B, 3]`` (m, float64) subtracted before the float32 fit and added
    back to its translation: float32 keeps about 7 digits, so a 6 cm cloud 1e5 m from the origin
    would lose its shape.

    x, y: the cloud's mean. z: 0 where the table prior applies (it needs the table at its
    height ``table_z``), else the cloud moved to lie one extent above the table, where the EMS
    start's own table test (:mod:`vtcm_jax.shape.ems`) also finds it off the table (centred on
    the table it could pass it).
    """
    m = msk[..., None]
    n = msk.sum(1)[:, None]
    ref = np.where(m, pts, 0.0).sum(1) / n
    lo = np.where(m, pts, np.inf).min(1)
    hi = np.where(m, pts, -np.inf).max(1)
    if opts.pose == "yaw" and opts.table == "on":
        on = np.ones(len(pts), bool)
    elif opts.pose == "yaw" and opts.table == "auto":
        # the EMS start's table test (vtcm_jax.shape.ems docstring), in float64: no more than
        # 5 % of the points more than 10 % of the cloud's height below the table, the lowest
        # within half its height of it
        h = hi[:, 2] - lo[:, 2]
        below = (msk & (pts[..., 2] < table_z - 0.1 * h[:, None])).sum(1) / n[:, 0]
        on = (below <= 0.05) & (lo[:, 2] <= table_z + 0.5 * h)
    else:
        on = np.zeros(len(pts), bool)
    ref[:, 2] = np.where(on, 0.0, lo[:, 2] - table_z - (hi - lo).max(1))
    return ref


def _checked_batch(points, mask):
    """``points`` as float64 (a far-off cloud keeps its digits until it is centred) and its
    mask, checked."""
    try:
        pts = np.asarray(points, dtype=np.float64)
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
    # validate_cloud's rank test, for every cloud at once: the singular values of each centred
    # cloud from its 3 x 3 scatter matrix (a degenerate cloud would fit as a zero-size shape)
    raw = np.where(msk[..., None], pts, 0.0)
    c = np.where(msk[..., None], raw - raw.sum(1, keepdims=True) / counts[:, None, None], 0.0)
    sv = np.sqrt(np.clip(np.linalg.eigvalsh(np.einsum("bni,bnj->bij", c, c)), 0.0, None))
    codes = rank_codes(sv[:, ::-1], np.linalg.norm(raw.reshape(len(raw), -1), axis=1))
    if codes.any():
        i = int(np.argmax(codes > 0))
        raise InputError(f"points: cloud {i}: {RANK_PROBLEMS[codes[i]]}")
    return pts, msk


def _pack(pts, msk, width: int | None = None):
    """Valid points first (in order), zeros under the mask, width :func:`capacity` of the
    largest cloud (or ``width``)."""
    order = np.argsort(~msk, axis=1, kind="stable")
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    msk = np.take_along_axis(msk, order, axis=1)
    cap = capacity(int(msk.sum(1).max())) if width is None else int(width)
    pts, msk = pts[:, :cap], msk[:, :cap]
    pad = cap - pts.shape[1]
    pts = np.pad(np.where(msk[..., None], pts, 0.0), ((0, 0), (0, pad), (0, 0)))
    return pts.astype(np.float32), np.pad(msk, ((0, 0), (0, pad)))


def fit_superquadric(points, *, outlier_ratio: float = 0.1, **kwargs) -> SuperquadricFit:
    """Fit one superquadric to one cloud ``points [N, 3]`` (m, world frame); see
    :func:`fit_superquadrics` for the options. Validates the cloud (:func:`vtcm_jax.io.clouds.
    validate_cloud`) and raises :class:`InputError` for a bad one."""
    pts = validate_cloud(points, name="points", dtype=np.float64)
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
