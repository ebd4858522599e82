"""The stopping rule of sequential interaction (vtcm_jax.pipelines.sequential) against an
online NumPy loop; the pushes themselves are tested beside the demo (tests/pipelines/
test_e2e.py), whose compiled programs they share."""

from __future__ import annotations

import numpy as np
import pytest

from vtcm_jax.pipelines import sequential as Q


def _online(mean, var, dt, approach, stop_std, max_pushes):
    """The robot's loop, step by step: push, filter, stop at the first sure step."""
    n, R, T1 = mean.shape
    out = []
    for i in range(n):
        curve_m, curve_v, pushes, steps, hit = [mean[i, 0, 0]], [var[i, 0, 0]], 0, 0, False
        for r in range(max_pushes):
            pushes += 1
            for k in range(1, T1):
                curve_m.append(mean[i, r, k])
                curve_v.append(var[i, r, k])
                steps += 1
                if stop_std is not None and np.sqrt(var[i, r, k]) / mean[i, r, k] <= stop_std:
                    hit = True
                    break
            if hit:
                break
        pad = max_pushes * (T1 - 1) + 1 - len(curve_m)
        curve_m += [curve_m[-1]] * pad
        curve_v += [curve_v[-1]] * pad
        robot = steps * dt + pushes * approach + (pushes - 1) * Q.REPOSITION_S
        out.append((np.array(curve_m), np.array(curve_v), pushes, steps * dt, robot, hit))
    return out


@pytest.mark.parametrize("stop_std,max_pushes", [(None, 3), (0.05, 3), (0.08, 2), (1e-6, 3)])
def test_stop_equals_the_online_loop(stop_std, max_pushes):
    rng = np.random.default_rng(0)
    n, R, Ts = 7, 3, 6
    mean = rng.uniform(0.2, 1.0, (n, R, Ts + 1))
    # the std shrinks along a push at an object-specific rate; rounds continue the belief
    rel = np.exp(-rng.uniform(0.02, 0.3, (n, 1)) * np.arange(R * Ts + 1)) * 0.3
    rel = np.stack([rel[:, r * Ts:(r + 1) * Ts + 1] for r in range(R)], 1)
    var = (rel * mean) ** 2
    rounds = Q.Rounds(mean, var, rng.normal(size=(n, R, 2)), rng.normal(size=(n, R, 2)),
                      np.zeros((n, R, 3)), np.zeros((n, R, Ts + 1, 3)), np.full((n, R), np.nan),
                      dt=0.1, approach_s=0.3)
    seq = Q.apply_stop(rounds, stop_std, max_pushes)
    for i, (cm, cv, pushes, contact, robot, hit) in enumerate(
            _online(mean, var, 0.1, 0.3, stop_std, max_pushes)):
        np.testing.assert_allclose(seq.mass_mean[i], cm)
        np.testing.assert_allclose(seq.mass_var[i], cv)
        assert seq.pushes[i] == pushes and seq.stopped[i] == hit
        assert seq.contact_s[i] == pytest.approx(contact)
        assert seq.robot_time_s[i] == pytest.approx(robot)
        assert np.isfinite(seq.contacts[i, :pushes]).all()
        assert np.isnan(seq.contacts[i, pushes:]).all()
    if stop_std == 0.08:  # some stop early, some run out of pushes: the rule is exercised
        assert 0 < seq.stopped.sum() < n and (seq.pushes < max_pushes).any()


def test_rounds_that_ended_early_are_padded_to_the_most_pushes():
    # every object sure within the first round (run_rounds ends there): the sequence still has
    # the shape of max_pushes rounds, held after the stop
    rng = np.random.default_rng(1)
    n, Ts = 4, 5
    mean = rng.uniform(0.2, 1.0, (n, 1, Ts + 1))
    var = (0.01 * mean) ** 2
    rounds = Q.Rounds(mean, var, rng.normal(size=(n, 1, 2)), rng.normal(size=(n, 1, 2)),
                      np.zeros((n, 1, 3)), np.zeros((n, 1, Ts + 1, 3)), np.full((n, 1), np.nan),
                      dt=0.1, approach_s=0.3)
    seq = Q.apply_stop(rounds, 0.05, max_pushes=3)
    assert seq.mass_mean.shape == (n, 3 * Ts + 1) and (seq.pushes == 1).all()
    np.testing.assert_array_equal(seq.mass_mean[:, 2:], np.repeat(mean[:, 0, 1:2], 3 * Ts - 1, 1))
    assert np.isnan(seq.contacts[:, 1:]).all() and seq.stopped.all()
