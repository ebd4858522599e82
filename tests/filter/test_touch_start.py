"""vtcm_jax.filter.touch_start: a push's contact path starts on the fitted footprint."""

from __future__ import annotations

import jax
import numpy as np

from vtcm_jax import filter as F
from vtcm_jax.dynamics import push as push_model


def _model(betas, starts, dirs, steps=4, speed=0.025, dt=0.1):
    """An InteractionModel holding only what touch_start reads: shapes and straight paths."""
    push = jax.vmap(push_model.make_params)(np.asarray(betas, np.float32))
    d = np.asarray(dirs, float)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = speed * dt * np.arange(steps + 1)  # [T+1] m along the line
    path = np.asarray(starts)[:, None] + t[None, :, None] * d[:, None]
    B = len(betas)
    return F.InteractionModel(push, np.asarray(path, np.float32), np.float32(speed * d),
                              np.full(B, dt, np.float32), np.zeros((B, 1, 3), np.float32),
                              np.ones((B, 1), bool), np.zeros((B, 3), np.float32), None)


def test_path_advances_to_the_footprint_by_the_gap():
    # a 4 cm disc at (0.1, -0.05) (eps2 = 1, ax = ay: a circle, whose gap along a line through
    # its centre is |start - centre| - R), and a 6 x 3 cm box turned 30 degrees pushed on its
    # long face's normal from 1 cm out: both pads start outside, so both paths move by the gap
    R, c = 0.04, np.array([0.1, -0.05])
    a = np.pi / 6
    u = np.array([np.cos(a), np.sin(a)])  # the box's x axis
    betas = [[1.0, 1.0, R, R, 0.05], [0.1, 0.1, 0.03, 0.015, 0.02]]
    poses = np.array([[*c, 0.7], [0.0, 0.0, a]])
    starts = np.array([c + (R + 0.023) * np.array([0.6, 0.8]), (0.03 + 0.01) * u])
    dirs = np.array([[-0.6, -0.8], -u])
    model = _model(betas, starts, dirs)
    got = F.touch_start(model, poses)
    shift = np.asarray(got.pusher) - np.asarray(model.pusher)  # [B, T+1, 2]
    # eps2 = 0.1 rounds the box's corners only: its face is flat to 1e-5 m at the centre
    gap = np.array([0.023, 0.01])  # m
    want = np.broadcast_to(gap[:, None, None] * dirs[:, None], shift.shape)
    np.testing.assert_allclose(shift, want, atol=1.5e-4)  # the 0.1 mm search step
    # the pad's motion is unchanged, and a path already touching is left alone (idempotent)
    np.testing.assert_allclose(np.diff(got.pusher, axis=1), np.diff(model.pusher, axis=1),
                               atol=1e-6)
    np.testing.assert_array_equal(F.touch_start(got, poses).pusher, got.pusher)


def test_a_pad_inside_the_fit_backs_off_to_its_boundary():
    # a 4 cm disc at the origin, the pad starting 12 mm inside it, pushed along -x
    model = _model([[1.0, 1.0, 0.04, 0.04, 0.05]], np.array([[0.028, 0.0]]), [[-1.0, 0.0]])
    got = F.touch_start(model, np.zeros((1, 3)))
    np.testing.assert_allclose(np.asarray(got.pusher) - np.asarray(model.pusher),
                               np.broadcast_to([0.012, 0.0], (1, 5, 2)), atol=1.5e-4)


def test_no_shift_where_the_line_misses_or_the_search_starts_inside():
    betas = [[1.0, 1.0, 0.04, 0.04, 0.05]] * 2 + [[1.0, 1.0, 0.12, 0.12, 0.05]]
    poses = np.zeros((3, 3))
    starts = np.array([[0.10, 0.0],  # 6 cm out, beyond TOUCH_REACH
                       [0.05, 0.06],  # a line that passes the disc by
                       [0.0, 0.0]])  # the centre of a 12 cm disc: no boundary within reach
    dirs = np.array([[-1.0, 0.0], [-1.0, 0.0], [-1.0, 0.0]])
    model = _model(betas, starts, dirs)
    np.testing.assert_array_equal(F.touch_start(model, poses).pusher, model.pusher)
