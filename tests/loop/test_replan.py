"""The planner's start in the loop: the measured state, or with planner latency the reference ahead while the robot
tracks it (``safety.track_error``)."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.loop import config, replan
from omega_jax.sim import control

WHEEL = config.LoopConfig().sim.robot.wheel_radius


def _line(speed: float, n: int = 12) -> control.Spline:
    """A uniform cubic B-spline on equally spaced collinear control points along x at the driving height: the robot
    moves at ``speed`` m/s (a B-spline reproduces linear functions) from x = 0 at t = 0."""
    dt = 0.5
    x = (np.arange(n) - 1.0) * speed * dt  # the curve at t = 0 is (q0 + 4 q1 + q2) / 6 = q1
    ctrl = np.stack([x, np.zeros(n), np.full(n, WHEEL)], -1)
    return control.Spline(jnp.asarray(ctrl, jnp.float32), jnp.asarray(dt, jnp.float32), jnp.ones(n - 3, bool))


def _cfg(latency: float, track_error: float) -> config.LoopConfig:
    cfg = config.LoopConfig()
    return dataclasses.replace(cfg, latency=config.LatencyConfig(planner=latency),
                               safety=dataclasses.replace(cfg.safety, track_error=track_error))


@pytest.mark.parametrize("offset, track_error, from_reference", [
    (0.1, 0.0, True),   # the check off: always the reference ahead
    (1.0, 0.0, True),
    (0.1, 0.3, True),   # on track
    (1.0, 0.3, False),  # 1 m off its reference: its measured state
])
def test_plan_start_follows_the_reference_only_while_the_robot_tracks_it(offset, track_error, from_reference):
    speed, t, latency = 1.2, 2.0, 0.1
    spline = _line(speed)
    measured = np.array([speed * t, offset, WHEEL])  # beside the reference at t, x the same
    qvel = np.array([0.3, -0.2, 0.0])
    pos, vel, acc, ground = replan.plan_start(_cfg(latency, track_error), spline, jnp.asarray(0.0),
                                              jnp.asarray(measured), jnp.asarray(qvel), jnp.asarray(t))
    assert bool(ground)
    if from_reference:  # the line at t + latency, moving at speed along x, not accelerating
        np.testing.assert_allclose(np.asarray(pos), [speed * (t + latency), 0.0, WHEEL], atol=1e-5)
        np.testing.assert_allclose(np.asarray(vel), [speed, 0.0, 0.0], atol=1e-5)
    else:
        np.testing.assert_allclose(np.asarray(pos), measured, atol=1e-6)
        np.testing.assert_allclose(np.asarray(vel), qvel, atol=1e-6)
    np.testing.assert_allclose(np.asarray(acc), 0.0, atol=1e-5)


def test_plan_start_without_latency_is_the_measured_state_on_the_driving_height():
    spline = _line(1.0)
    pos, vel, _, ground = replan.plan_start(_cfg(0.0, 0.3), spline, jnp.asarray(0.0),
                                            jnp.asarray([2.0, 1.0, WHEEL + 0.01]), jnp.asarray([0.5, 0.0, 0.2]),
                                            jnp.asarray(1.0))
    assert bool(ground)  # within ground_judge of the wheels: on the ground, at the driving height, not climbing
    np.testing.assert_allclose(np.asarray(pos), [2.0, 1.0, WHEEL], atol=1e-6)
    np.testing.assert_allclose(np.asarray(vel), [0.5, 0.0, 0.0], atol=1e-6)


def test_track_error_must_not_be_negative():
    with pytest.raises(ValueError, match="track_error"):
        config.SafetyConfig(track_error=-0.1)
