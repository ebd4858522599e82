"""Sensor models of the real set-up: the stereo depth camera and the finger's force/torque sensor.

Both are pure JAX functions of (true signal, PRNG key, parameters), written for one image / one
push and batched with ``vmap``. Parameters are NamedTuples of arrays (vmappable); counts are
static keywords.

Stereo depth (:func:`stereo_depth`), a Stereolabs ZED 2i-like camera (the rig of
:mod:`vtcm_jax.geometry.camera`):

* baseline ``b = 0.12 m`` (12 cm in the encyclopedia.pub "ZED Depth Sensors" entry, after the
  Stereolabs datasheet; 120 mm, the ZED ROS wrapper's default, github.com/stereolabs/
  zed-ros-wrapper issue 25; Stereolabs' depth-sensing overview gives 6-12 cm over its range);
  native focal length ``f = 530 px`` at HD720 (2.1 mm lens, 110 deg horizontal field of view,
  stereolabs.com/docs/depth-sensing/depth-settings; the value
  :data:`vtcm_jax.geometry.camera.ZED2I_K` already uses); minimum depth 0.3 m, maximum 20 m
  (same page);
* depth noise from the disparity error: ``Z = f b / d``, so ``sigma_Z = Z^2 sigma_d / (f b)``.
  ``sigma_d = 0.2 px``: block matching on well-textured rectified pairs reaches about 1/20 px
  (Sabater, Morel, Delon, "How accurate can block matches be in stereo vision?", SIAM J.
  Imaging Sci. 2011, abstract), under good signal-to-noise ratios. Real, weakly textured
  table-top scenes are worse; our assumption is 4x that bound, 0.2 px, giving 0.6 mm at
  0.45 m;
* holes where the right eye cannot see the left eye's point (the left-right consistency check
  of the matcher rejects them; the ZED SDK returns NaN, "OCCLUSION_VALUE", for such pixels,
  stereolabs.com/docs/v3/depth-sensing/depth-settings): a pixel is occluded when a nearer
  pixel to its right (within ``max_shift`` image pixels) covers it in the right eye, i.e.
  ``d[j + k] - k >= d[j] + 0.5`` for some ``k`` (``d`` = disparity in image pixels);
* flying pixels: a matching window straddling a depth discontinuity returns a depth between
  the two surfaces. A pixel is at a discontinuity when the second difference of the disparity
  along a row or a column exceeds ``edge_rel`` times its disparity (a step of ``edge_rel Z``
  in depth; a plane has an affine disparity, so a slanted table is no edge); with probability
  ``p_flying`` it gets a depth uniform between the minimum and maximum of its 3 x 3
  neighbourhood (a project assumption: stereo datasheets give no rate);
* invalid pixels carry depth 0 (the repository's "no return" value).

Force/torque (:func:`force_sensor`): the Robotiq FT 300-S, the six-axis sensor made for the UR
arms of the paper's set-up, with the finger mounted on it:

* output stream 100 Hz, forces as 16-bit integers ``F * 100`` (N), hence a quantisation step
  (LSB) of 0.01 N (FT 300-S instruction manual, Sec. 4.4.2 "Data stream");
* noise 0.1 N per sample (:data:`FT300_NOISE_STD`): the FT 300-S's 0.1 N force resolution and
  100 Hz rate in roboticscenter.ai's force/torque sensor selection guide. Robotiq's own
  specification sheet calls 0.1 N (Fx, Fy, Fz) the "signal noise", the 1-sigma of a no-load
  signal; that sheet was not among the pages found, so read 0.1 N as that 1-sigma on the
  guide's figure;
* bandwidth: not documented; we assume a first-order anti-alias low-pass at a quarter of the
  stream rate (25 Hz, ``tau = 6.4 ms``);
* bias and drift: not documented; we assume an untared offset of 1 N (std, per axis; strain
  gauge offsets after mounting are of this order for a 300 N sensor) and a random-walk drift of
  0.005 N / sqrt(s) (0.016 N over a 10 s push, well below the noise), both removed by the tare.

A push starts as on the robot: the pad approaches for :data:`APPROACH_S` s without load
(:func:`with_approach`), and :func:`tare` subtracts the mean reading of that window. It ends as
on the robot too: the pad leaves the object, and after one settling reading
(:data:`vtcm_jax.io.logs.RETREAT_GAP`, 15 low-pass time constants) the sensor reads
:data:`RETREAT_S` s without load again (:func:`push_readings`). Online, during the push, only the
approach window exists; once the push is over, the offset can be interpolated between the two
windows (``make_observations(..., retreat=)``), which halves the variance of the offset left
after the tare and removes the drift's linear part.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from vtcm_jax.io.logs import RETREAT_GAP

# ----------------------------------------------------------------------------- stereo depth


class StereoParams(NamedTuple):
    """Stereo depth camera parameters (scalars, arrays so they can be vmapped)."""

    baseline: jax.Array  # [] m
    focal_native: jax.Array  # [] px, focal length at the matcher's resolution (noise law)
    sigma_disparity: jax.Array  # [] px, std of the sub-pixel disparity error
    z_min: jax.Array  # [] m, nearer returns are holes
    z_max: jax.Array  # [] m, farther returns are holes
    edge_rel: jax.Array  # [] disparity second difference / disparity marking a discontinuity
    p_flying: jax.Array  # [] probability that a discontinuity pixel is a flying pixel


def zed2i_stereo(**over) -> StereoParams:
    """The ZED 2i parameters of the module docstring (keywords override fields)."""
    p = dict(baseline=0.12, focal_native=530.0, sigma_disparity=0.2, z_min=0.3, z_max=20.0,
             edge_rel=0.02, p_flying=0.3)
    p.update(over)
    return StereoParams(**{k: jnp.asarray(v, jnp.float32) for k, v in p.items()})


class StereoDepth(NamedTuple):
    """One measured depth image of :func:`stereo_depth` with its flying and hole masks."""

    depth: jax.Array  # [H, W] measured depth, m (0: hole)
    flying: jax.Array  # [H, W] bool, the pixel is a flying pixel
    hole: jax.Array  # [H, W] bool, a valid true depth lost (occlusion or range)


def depth_sigma(Z, params: StereoParams):
    """Depth noise std ``Z^2 sigma_d / (f b)`` (m) at depth ``Z`` (m), any shape."""
    return Z**2 * params.sigma_disparity / (params.focal_native * params.baseline)


def occluded_in_right_eye(depth, fx, baseline, *, max_shift: int = 24):
    """``[H, W]`` bool: pixels of the left (reference) image hidden from the right eye.

    ``depth [H, W]`` m (0: no return), ``fx`` the image's focal length in pixels. The right eye
    sits ``baseline`` along the camera's +x; pixel ``j`` is hidden when a pixel ``j + k``
    (``1 <= k <= max_shift``) has ``d[j + k] - k >= d[j] + 0.5``, ``d = fx b / Z``.
    """
    valid = depth > 0
    d = jnp.where(valid, fx * baseline / jnp.where(valid, depth, 1.0), -jnp.inf)
    W = depth.shape[1]
    padded = jnp.pad(d, ((0, 0), (0, max_shift)), constant_values=-jnp.inf)
    ks = jnp.arange(1, max_shift + 1)
    # [K, H, W]: d[j + k] - k for every shift, by dynamic slices of the padded disparity
    shifted = jax.vmap(lambda k: jax.lax.dynamic_slice_in_dim(padded, k, W, axis=1) - k)(ks)
    return valid & (jnp.max(shifted, axis=0) >= d + 0.5)


def depth_span(depth):
    """``(lo, hi)`` ``[H, W]``: min and max valid depth over each pixel's 3 x 3 neighbourhood
    (the pixel itself when it is the only valid one; 0 where none is valid)."""
    valid = depth > 0
    big = jnp.where(valid, depth, jnp.inf)
    small = jnp.where(valid, depth, -jnp.inf)
    win = lambda x, op, init: jax.lax.reduce_window(x, init, op, (3, 3), (1, 1), "SAME")
    lo = win(big, jax.lax.min, jnp.inf)
    hi = win(small, jax.lax.max, -jnp.inf)
    ok = jnp.isfinite(lo)
    return jnp.where(ok, lo, 0.0), jnp.where(ok, hi, 0.0)


def discontinuity(depth, rel):
    """``[H, W]`` bool: valid pixels where ``max(|d_x''|, |d_y''|) > rel d`` (disparity
    ``d = 1 / Z`` up to a constant; second differences with the neighbours, a missing neighbour
    counts as the pixel itself)."""
    valid = depth > 0
    d = jnp.where(valid, 1.0 / jnp.where(valid, depth, 1.0), 0.0)
    pad = jnp.pad(d, 1, mode="edge")
    vpad = jnp.pad(valid, 1, mode="edge")
    H, W = depth.shape
    nb = lambda a, i, j: jax.lax.dynamic_slice(a, (1 + i, 1 + j), (H, W))
    side = lambda i, j: jnp.where(nb(vpad, i, j), nb(pad, i, j), d)
    ddx = side(0, -1) - 2 * d + side(0, 1)
    ddy = side(-1, 0) - 2 * d + side(1, 0)
    return valid & (jnp.maximum(jnp.abs(ddx), jnp.abs(ddy)) > rel * d)


def stereo_depth(depth, fx, key, params: StereoParams, *, max_shift: int = 24) -> StereoDepth:
    """Measured depth of one true depth image ``[H, W]`` (m, 0: no return), module docstring.

    ``fx``: the image's focal length (px) for the occlusion geometry; the noise uses the native
    ``params.focal_native``. Order: occlusion and range holes, flying pixels (from the true
    depths), then Gaussian noise ``depth_sigma`` on every valid pixel.
    """
    k_fly, k_mix, k_noise = jax.random.split(key, 3)
    valid = depth > 0
    occ = occluded_in_right_eye(depth, fx, params.baseline, max_shift=max_shift)
    lo, hi = depth_span(depth)
    edge = discontinuity(depth, params.edge_rel)
    flying = edge & ~occ & (jax.random.uniform(k_fly, depth.shape) < params.p_flying)
    Z = jnp.where(flying, lo + jax.random.uniform(k_mix, depth.shape) * (hi - lo), depth)
    Z = Z + depth_sigma(Z, params) * jax.random.normal(k_noise, depth.shape)
    in_range = (Z >= params.z_min) & (Z <= params.z_max)
    keep = valid & ~occ & in_range
    return StereoDepth(jnp.where(keep, Z, 0.0), flying & keep, valid & ~keep)


# ----------------------------------------------------------------------------- force sensor
FT300_RATE = 100.0  # Hz, data stream rate (manual Sec. 4.4.2)
FT300_LSB = 0.01  # N, 16-bit stream of F * 100
FT300_NOISE_STD = 0.1  # N, documented signal noise of Fx, Fy (1 sigma, per 100 Hz sample)
FT300_OVERSAMPLE = 10  # stream samples per 0.1 s control step (sim.rollout.DT)
# N, white noise of one 0.1 s reading (the mean of 10 stream samples): 0.0316 N. The value for the
# filter's force noise (``--force-noise``) once the sensor model feeds the loop.
FT300_STEP_NOISE_STD = (FT300_NOISE_STD**2 + FT300_LSB**2 / 12.0) ** 0.5 / FT300_OVERSAMPLE**0.5
APPROACH_S = 0.3  # s, zero-load approach of the pad before contact (tare window)
RETREAT_S = 0.3  # s, zero-load window after the pad has left the object (as long as the approach)


class ForceSensorParams(NamedTuple):
    """Force sensor parameters (per axis; arrays so they can be vmapped)."""

    noise_std: jax.Array  # [] N, white noise per sample
    lsb: jax.Array  # [] N, quantisation step (<= 0: none)
    tau: jax.Array  # [] s, first-order low-pass time constant (0: none)
    bias_std: jax.Array  # [] N, std of the initial (untared) offset
    drift_rw: jax.Array  # [] N / sqrt(s), random-walk intensity of the offset


def ft300(**over) -> ForceSensorParams:
    """Robotiq FT 300-S parameters (module docstring; keywords override fields)."""
    p = dict(noise_std=FT300_NOISE_STD, lsb=FT300_LSB, tau=1.0 / (2 * jnp.pi * 25.0),
             bias_std=1.0, drift_rw=0.005)
    p.update(over)
    return ForceSensorParams(**{k: jnp.asarray(v, jnp.float32) for k, v in p.items()})


def lowpass(x, dt, tau, y0=None):
    """First-order low-pass of ``x [T, ...]`` sampled at ``dt`` (s), starting at ``y0`` (default
    rest, 0).

    Exact discretisation for a zero-order-hold input: ``y_k = y_{k-1} + a (x_k - y_{k-1})``,
    ``a = 1 - exp(-dt / tau)``; a unit step at sample 0 gives ``y_k = 1 - exp(-(k+1) dt / tau)``.
    ``tau = 0`` passes ``x`` through.
    """
    a = jnp.where(tau > 0, -jnp.expm1(-dt / jnp.where(tau > 0, tau, 1.0)), 1.0)

    def step(y, xk):
        y = y + a * (xk - y)
        return y, y

    _, ys = jax.lax.scan(step, jnp.zeros_like(x[0]) if y0 is None else y0, x)
    return ys


def quantise(x, lsb):
    """Round to multiples of ``lsb`` (N); ``lsb <= 0`` passes ``x`` through."""
    q = jnp.where(lsb > 0, lsb, 1.0)
    return jnp.where(lsb > 0, q * jnp.round(x / q), x)


def force_sensor(force, key, params: ForceSensorParams, *, dt: float, oversample: int = 1,
                 tail: int = 0):
    """Readings ``[T + tail, 2]`` (N) of a true force trajectory ``force [T, 2]`` (N) at period
    ``dt``, then of ``tail`` periods of zero force.

    The sensor samples ``oversample`` times per period (``dt / oversample``, e.g. 10 for the
    100 Hz stream under a 0.1 s control step), holding the true force over the period: low-pass
    (``tau``), plus offset (``N(0, bias_std^2)`` then a random walk of intensity ``drift_rw``),
    plus white noise (``noise_std``), quantised to ``lsb``. A reading is the mean of the
    period's samples (the logger averages the stream over a control step, as the simulator
    averages the servo force over its physics steps). The tail continues the same low-pass and
    offset from where the force ends, with its own draws, so the first ``T`` readings do not
    depend on ``tail``. Write for one push; ``vmap`` batches.
    """
    k_b, k_w, k_n = jax.random.split(key, 3)
    n = int(oversample)
    h = dt / n

    def read(y, bias0, k_w, k_n):  # low-passed force y [m, 2] -> (readings, offset path)
        steps = jnp.sqrt(h) * params.drift_rw * jax.random.normal(k_w, y.shape)
        bias = bias0 + jnp.cumsum(steps, 0)
        raw = quantise(y + bias + params.noise_std * jax.random.normal(k_n, y.shape), params.lsb)
        return raw.reshape(-1, n, y.shape[1]).mean(1), bias

    x = jnp.repeat(force, n, axis=0)  # [T n, 2] zero-order hold
    y = lowpass(x, h, params.tau)
    out, bias = read(y, params.bias_std * jax.random.normal(k_b, (1, x.shape[1])), k_w, k_n)
    if tail <= 0:
        return out
    yt = lowpass(jnp.zeros((tail * n, x.shape[1]), x.dtype), h, params.tau, y0=y[-1])
    back, _ = read(yt, bias[-1], *jax.random.split(jax.random.fold_in(key, 1)))
    return jnp.concatenate([out, back])


def step_noise_std(params: ForceSensorParams, oversample: int):
    """Std (N) of the white noise in one reading, the mean of ``oversample`` samples:
    ``sqrt(noise_std^2 + lsb^2 / 12) / sqrt(oversample)`` (the quantisation error, uniform
    over one LSB since the noise spans many LSBs, adds ``lsb^2 / 12``; 1 % for the FT 300)."""
    return jnp.sqrt(params.noise_std**2 + params.lsb**2 / 12.0) / jnp.sqrt(oversample)


def approach_steps(dt: float, approach_s: float = APPROACH_S) -> int:
    """Number of zero-load control steps of the approach (at least one)."""
    return max(1, int(round(approach_s / dt)))


def with_approach(force, dt: float, approach_s: float = APPROACH_S):
    """The true force ``[T, 2]`` with the zero-load approach prepended: ``[n0 + T, 2]``,
    ``n0 = approach_steps(dt, approach_s)`` (the pad moves toward the object untouched)."""
    n0 = approach_steps(dt, approach_s)
    return jnp.concatenate([jnp.zeros((n0,) + force.shape[1:], force.dtype), force])


def tare(readings, n0: int):
    """Tared readings ``[T, 2]`` of ``readings [n0 + T, 2]``: the mean of the first ``n0``
    (zero-load) readings is the offset, subtracted from the rest."""
    return readings[n0:] - jnp.mean(readings[:n0], axis=0)


# one program per batch shape: run op by op under vmap, the two low-pass scans cost about a second a
# call (a CLI batch, a push of `vtcm demo --max-pushes`), more than the MJX push it follows
@functools.partial(jax.jit, static_argnames=("dt", "oversample", "approach_s", "retreat_s"))
def push_readings(force, key, params: ForceSensorParams, *, dt: float,
                  oversample: int = FT300_OVERSAMPLE, approach_s: float = APPROACH_S,
                  retreat_s: float = RETREAT_S, extra_std: float = 0.0):
    """What the sensor logs for a batch of pushes: ``(approach [B, n0, 2], readings [B, T, 2],
    retreat [B, nr, 2])`` (N) of the true forces ``force [B, T, 2]`` (N, period ``dt`` s), each
    push read by :func:`force_sensor` after its zero-load approach (:func:`with_approach`,
    ``n0 = approach_steps(dt, approach_s)``) and before its zero-load retreat (``nr`` readings
    of ``retreat_s``, 0 for none, after :data:`RETREAT_GAP` settling readings that are not
    logged), with its own key (``key`` split over ``B``), plus optional extra white noise
    ``extra_std`` (N per reading, e.g. ``vtcm simulate --force-noise``). The readings are untared:
    :func:`tare`, or the filter's ``make_observations(..., approach=, retreat=)``, removes the
    offset."""
    n0 = approach_steps(dt, approach_s)
    nr = int(round(retreat_s / dt)) if retreat_s > 0 else 0
    tail = nr + RETREAT_GAP if nr else 0
    k_s, k_x = jax.random.split(key)
    keys = jax.random.split(k_s, force.shape[0])
    one = lambda f, k: force_sensor(with_approach(f, dt, approach_s), k, params, dt=dt,
                                    oversample=oversample, tail=tail)
    r = jax.vmap(one)(jnp.asarray(force, jnp.float32), keys)
    T = force.shape[1]
    head = r[:, :n0 + T] + extra_std * jax.random.normal(k_x, (r.shape[0], n0 + T, r.shape[2]))
    back = r[:, n0 + T + RETREAT_GAP:]
    back = back + extra_std * jax.random.normal(jax.random.fold_in(k_x, 1), back.shape)
    return head[:, :n0], head[:, n0:], back
