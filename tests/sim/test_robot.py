"""The robot's MJCF (checked with C MuJoCo) and the wheel-ground model."""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from omega_jax.sim import worlds
from omega_jax.sim.robot import GRAVITY, RobotConfig, wheel_wrench

ROBOT = RobotConfig()


def _model():
    return mujoco.MjModel.from_xml_string(worlds.world_xml(worlds.world_config("toy"), ROBOT))


def test_mjcf_mass_actuators_and_hover_thrust_in_c_mujoco():
    m = _model()
    d = mujoco.MjData(m)
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "agr")
    assert m.body_subtreemass[body] == pytest.approx(ROBOT.mass)
    assert m.nu == 4 and m.nmocap == 3 and m.nv == 6
    np.testing.assert_allclose(m.actuator_ctrlrange, [[0, ROBOT.thrust_max]] * 4)
    # Equal thrusts of m g / 4 balance the weight and give no torque: zero acceleration.
    d.qpos[2] = 1.0
    d.ctrl[:] = ROBOT.mass * GRAVITY / 4
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qacc, 0.0, atol=1e-9)
    # One rotor stronger: yaw torque with the sign of its spin.
    d.ctrl[0] += 1.0
    mujoco.mj_forward(m, d)
    assert np.sign(d.qacc[5]) == np.sign(ROBOT.rotor_spin()[0])
    assert m.ngeom == sum(m.geom_contype == 0)  # nothing collides inside MJX


def _wrench(pos, vel, rot=np.eye(3), omega=np.zeros(3)):
    return np.asarray(wheel_wrench(ROBOT, jnp.asarray(pos, jnp.float32), jnp.asarray(rot, jnp.float32),
                                   jnp.asarray(vel, jnp.float32), jnp.asarray(omega, jnp.float32)))


def test_wheels_carry_the_weight_at_a_small_sink():
    sink = ROBOT.mass * GRAVITY / (2 * ROBOT.wheel_stiffness)
    w = _wrench([0, 0, ROBOT.wheel_radius - sink], [0, 0, 0])
    np.testing.assert_allclose(w[2], ROBOT.mass * GRAVITY, rtol=1e-3)
    np.testing.assert_allclose(w[[0, 1, 3, 4, 5]], 0.0, atol=1e-4)
    assert sink < 0.003
    np.testing.assert_allclose(_wrench([0, 0, ROBOT.wheel_radius + 0.01], [1, 1, -1]), 0.0)  # airborne


def test_wheels_roll_forward_but_resist_sideways():
    z = ROBOT.wheel_radius - 0.002
    fwd = _wrench([0, 0, z], [1.0, 0, 0])
    side = _wrench([0, 0, z], [0, 1.0, 0])
    normal = fwd[2]
    # Forward: only rolling resistance; sideways: friction up to mu N, opposing the slip.
    assert -ROBOT.rolling_resistance * normal * 1.01 < fwd[0] < 0
    assert abs(fwd[1]) < 1e-5
    assert side[1] < 0 and abs(side[1]) <= ROBOT.friction * normal + 1e-4
    assert abs(side[1]) > 10 * abs(fwd[0])
    # Heading rotated by 90 degrees swaps the roles.
    yaw90 = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(_wrench([0, 0, z], [0, 1.0, 0], rot=yaw90)[:3], yaw90 @ fwd[:3], atol=1e-4)
