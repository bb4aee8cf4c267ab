"""B-spline reference against scipy; mixer allocation; the controllers' equilibrium and force laws."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import BSpline

from omega_jax.sim import control
from omega_jax.sim.robot import GRAVITY, RobotConfig

ROBOT = RobotConfig()
CFG = control.ControlConfig()


def test_reference_matches_scipy_bspline():
    rng = np.random.default_rng(0)
    ctrl = rng.normal(size=(9, 3))
    dt = 0.7
    spline = control.Spline(jnp.asarray(ctrl, jnp.float32), jnp.asarray(dt, jnp.float32), jnp.zeros(6, bool))
    knots = (np.arange(len(ctrl) + 4) - 3) * dt
    ref_spline = BSpline(knots, ctrl, 3)
    ts = np.linspace(0.01, float(spline.duration) - 0.01, 37)
    refs = jax.vmap(lambda t: control.reference_at(spline, t))(jnp.asarray(ts, jnp.float32))
    np.testing.assert_allclose(refs.pos, ref_spline(ts), atol=1e-5)
    np.testing.assert_allclose(refs.vel, ref_spline(ts, 1), atol=1e-4)
    np.testing.assert_allclose(refs.acc, ref_spline(ts, 2), atol=1e-3)
    vel = ref_spline(ts, 1)
    np.testing.assert_allclose(refs.yaw, np.arctan2(vel[:, 1], vel[:, 0]), atol=1e-4)


def test_spline_through_starts_and_ends_at_rest_with_segment_modes():
    pts = np.array([[0.0, 0, 0.1], [1, 0, 0.1], [2, 1, 1.0], [3, 1, 0.1]])
    modes = np.array([1, 1, 0, 0, 1], bool)
    spline = control.spline_through(pts, 0.5, modes)
    start, end = control.reference_at(spline, jnp.asarray(0.0)), control.reference_at(spline, spline.duration)
    np.testing.assert_allclose(start.pos, pts[0], atol=1e-6)
    np.testing.assert_allclose(end.pos, pts[-1], atol=1e-6)
    np.testing.assert_allclose(start.vel, 0, atol=1e-6)
    np.testing.assert_allclose(end.vel, 0, atol=1e-6)
    seg_modes = [bool(control.reference_at(spline, jnp.asarray(0.5 * i + 0.25)).ground) for i in range(5)]
    assert seg_modes == list(modes)
    with pytest.raises(ValueError, match="one mode per segment"):
        control.spline_through(pts, 0.5, modes[:3])


def test_mixer_reproduces_feasible_wrenches_and_drops_yaw_first():
    a = control.mixer_matrix(ROBOT)
    wrench = jnp.array([14.0, 0.05, -0.08, 0.02])
    u = control.mix(ROBOT, wrench)
    np.testing.assert_allclose(a @ np.asarray(u), wrench, atol=1e-5)
    # Infeasible yaw demand: thrust, roll and pitch are kept, yaw is reduced, rotors stay in range.
    greedy = jnp.array([4.0, 0.05, 0.0, 5.0])
    u = np.asarray(control.mix(ROBOT, greedy))
    assert np.all(u >= 0) and np.all(u <= ROBOT.thrust_max)
    got = a @ u
    np.testing.assert_allclose(got[:3], greedy[:3], atol=1e-5)
    assert 0 < got[3] < greedy[3]


def _level_state(z):
    return jnp.array([0.0, 0.0, z]), jnp.eye(3), jnp.zeros(3), jnp.zeros(3)


def test_hover_equilibrium_thrust_is_weight_over_four():
    ref = control.Reference(jnp.array([0.0, 0, 1.0]), jnp.zeros(3), jnp.zeros(3), jnp.asarray(0.0), jnp.asarray(False))
    u = control.rotor_thrusts(CFG, ROBOT, ref, *_level_state(1.0))
    np.testing.assert_allclose(u, ROBOT.mass * GRAVITY / 4, rtol=1e-5)


def test_ground_force_leans_along_heading_and_never_lifts_off():
    heading = jnp.array([1.0, 0, 0])
    ref = control.Reference(jnp.array([5.0, 0, 0.1]), jnp.array([1.0, 0, 0]), jnp.zeros(3), jnp.asarray(0.0), jnp.asarray(True))
    force, yaw = control.desired_force(CFG, ROBOT, ref, jnp.array([0.0, 0, 0.1]), jnp.zeros(3), heading)
    force = np.asarray(force)
    assert force[0] > 0 and abs(force[1]) < 1e-6
    assert force[2] <= CFG.max_lift * ROBOT.mass * GRAVITY + 1e-4
    assert np.arctan2(force[0], force[2]) <= CFG.max_tilt + 1e-5
    assert float(yaw) == pytest.approx(0.0, abs=1e-6)
    # A target to the left turns the desired heading left; the push follows the wheels' heading only, and the
    # thrust rises to max_lift for the rotors' yaw torque.
    ref_left = ref.replace(pos=jnp.array([0.0, 3.0, 0.1]), vel=jnp.zeros(3))
    force, yaw = control.desired_force(CFG, ROBOT, ref_left, jnp.array([0.0, 0, 0.1]), jnp.zeros(3), heading)
    assert float(yaw) == pytest.approx(np.pi / 2, abs=1e-5)
    np.testing.assert_allclose(np.asarray(force)[:2], 0.0, atol=1e-5)
    np.testing.assert_allclose(float(force[2]), CFG.max_lift * ROBOT.mass * GRAVITY, rtol=1e-5)


def _ground_push(angle, vel):
    """The ground force's component along the heading (+x) for a target 2 m away at ``angle`` (rad) from it,
    the robot moving at ``vel`` (3,), and the force's lift."""
    pos = jnp.array([0.0, 0, 0.1])
    ref = control.Reference(pos + 2.0 * jnp.array([np.cos(angle), np.sin(angle), 0.0]), jnp.zeros(3), jnp.zeros(3),
                            jnp.asarray(0.0), jnp.asarray(True))
    force, _ = control.desired_force(CFG, ROBOT, ref, pos, jnp.asarray(vel, jnp.float32), jnp.array([1.0, 0, 0]))
    return float(force[0]), float(force[2])


def test_ground_push_waits_for_the_heading_and_braking_does_not():
    """Speeding up along the heading fades with the heading error (cosine, to zero at ``align_angle``) and the
    lift rises toward max_lift meanwhile; a push that brakes the robot's rolling is never held back."""
    mg = ROBOT.mass * GRAVITY
    full, lift = _ground_push(0.0, np.zeros(3))
    max_push = CFG.max_lift * mg * np.tan(CFG.max_tilt)
    assert full == pytest.approx(max_push, rel=1e-5)  # 8 N of position error: saturated
    np.testing.assert_allclose(lift, full / np.tan(CFG.max_tilt), rtol=1e-5)
    off = np.cos(CFG.align_angle)
    for angle in (0.3, 0.6, 0.9):
        push, lift = _ground_push(angle, np.zeros(3))
        align = (np.cos(angle) - off) / (1 - off)
        raw = min(CFG.ground_kp * 2.0 * np.cos(angle), max_push)
        assert push == pytest.approx(raw * align, rel=1e-4), angle
        assert lift >= (CFG.min_lift + (CFG.max_lift - CFG.min_lift) * (1 - align)) * mg - 1e-4
    assert _ground_push(CFG.align_angle + 0.1, np.zeros(3))[0] == pytest.approx(0.0, abs=1e-6)
    # Target 80 degrees off the heading, ahead: rolling forward at 0.1 m/s the push would speed the robot up, so
    # there is none; at 1 m/s it brakes (the velocity error wins), and so it does with the target behind.
    assert _ground_push(np.radians(80), [0.1, 0, 0])[0] == pytest.approx(0.0, abs=1e-5)
    brake, _ = _ground_push(np.radians(80), [1.0, 0, 0])
    assert brake == pytest.approx(CFG.ground_kp * 2.0 * np.cos(np.radians(80)) - CFG.ground_kv * 1.0, rel=1e-4)
    brake, _ = _ground_push(np.radians(100), [1.0, 0, 0])
    assert brake == pytest.approx(-CFG.ground_kp * 2.0 * np.cos(np.radians(80)) - CFG.ground_kv * 1.0, rel=1e-4)


def test_ground_target_behind_is_reached_in_reverse_and_rest_keeps_yaw():
    heading = jnp.array([np.cos(0.3), np.sin(0.3), 0.0])
    pos = jnp.array([0.0, 0, 0.1])
    behind = control.Reference(pos - 2.0 * heading, jnp.zeros(3), jnp.zeros(3), jnp.asarray(0.0), jnp.asarray(True))
    force, yaw = control.desired_force(CFG, ROBOT, behind, pos, jnp.zeros(3), heading)
    assert np.mod(float(yaw) - 0.3 + np.pi, 2 * np.pi) - np.pi == pytest.approx(0.0, abs=1e-5)
    np.testing.assert_allclose(np.asarray(force)[:2] @ np.asarray(heading)[:2], -np.linalg.norm(np.asarray(force)[:2]), rtol=1e-5)
    assert np.asarray(force)[:2] @ np.asarray(heading)[:2] < 0  # pushes backwards
    for ground in (True, False):  # a reference at rest (yaw 0 by its own definition) keeps the robot's yaw
        hold = behind.replace(pos=pos, ground=jnp.asarray(ground))
        _, yaw = control.desired_force(CFG, ROBOT, hold, pos, jnp.zeros(3), heading)
        assert float(yaw) == pytest.approx(0.3, abs=1e-5)


def test_ground_target_behind_without_reverse_turns_to_face_it():
    """With ``reverse`` off the commanded heading is the way to the target (forward), and the robot does not push
    toward it until it faces it (the align fade): it turns first, however far behind the target lies."""
    cfg = dataclasses.replace(CFG, reverse=False)
    heading = jnp.array([np.cos(0.3), np.sin(0.3), 0.0])
    pos = jnp.array([0.0, 0, 0.1])
    for off in (np.pi, 2.0, -2.5):  # rad from the heading, all behind
        away = jnp.array([np.cos(0.3 + off), np.sin(0.3 + off), 0.0])
        ref = control.Reference(pos + 2.0 * away, jnp.zeros(3), jnp.zeros(3), jnp.asarray(0.0), jnp.asarray(True))
        force, yaw = control.desired_force(cfg, ROBOT, ref, pos, jnp.zeros(3), heading)
        want = np.arctan2(float(away[1]), float(away[0]))
        assert np.mod(float(yaw) - want + np.pi, 2 * np.pi) - np.pi == pytest.approx(0.0, abs=1e-5), off
        assert np.asarray(force)[:2] @ np.asarray(heading)[:2] == pytest.approx(0.0, abs=1e-5), off  # turns, no push
        _, yaw_rev = control.desired_force(CFG, ROBOT, ref, pos, jnp.zeros(3), heading)  # the default reverses
        assert np.cos(float(yaw_rev) - want) < 0, off


def test_large_yaw_error_keeps_the_tilt_authority():
    """Hovering level with the commanded yaw nearly opposite: the pitch torque still leans the thrust toward the
    commanded force about as hard as with the yaw aligned (Lee's e_R alone fades to zero, tilt and yaw parts
    both, as the yaw error nears pi: the robot then neither turns nor leans and cannot brake)."""
    pos, rot, vel, omega = _level_state(1.0)

    def pitch_torque(yaw):
        ref = control.Reference(jnp.array([0.0, 0, 1.0]), jnp.array([-1.0, 0, 0]), jnp.zeros(3), jnp.asarray(yaw), jnp.asarray(False))
        return float((control.mixer_matrix(ROBOT) @ np.asarray(control.rotor_thrusts(CFG, ROBOT, ref, pos, rot, vel, omega)))[2])

    aligned = pitch_torque(0.0)
    assert aligned < 0  # the force wants -x (the velocity error): b3 tips toward -x, a negative torque about body y
    for yaw in (2.0, np.pi - 0.01):
        assert pitch_torque(yaw) < 0.5 * aligned, yaw


def test_attitude_error_produces_restoring_torque():
    ref = control.Reference(jnp.array([0.0, 0, 1.0]), jnp.zeros(3), jnp.zeros(3), jnp.asarray(0.0), jnp.asarray(False))
    roll = 0.2
    rot = jnp.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]], jnp.float32)
    u = control.rotor_thrusts(CFG, ROBOT, ref, jnp.array([0.0, 0, 1.0]), rot, jnp.zeros(3), jnp.zeros(3))
    wrench = control.mixer_matrix(ROBOT) @ np.asarray(u)
    assert wrench[1] < 0  # rolled +x: torque about -x


def test_quat_to_rot_matches_mujoco():
    import mujoco

    q = np.random.default_rng(2).normal(size=4)
    q /= np.linalg.norm(q)
    ref = np.zeros(9)
    mujoco.mju_quat2Mat(ref, q)
    np.testing.assert_allclose(control.quat_to_rot(jnp.asarray(q)), ref.reshape(3, 3), atol=1e-6)
