"""MJX simulation of the air-ground robot: the robot model, its controllers and rotor power, the paper's worlds and the
simulator's reset/step. The Brax environment is :mod:`omega_jax.sim.brax_env` (it needs brax; import it on its own).
"""

from omega_jax.sim.control import (
    ControlConfig,
    Reference,
    Spline,
    desired_force,
    mix,
    mixer_matrix,
    quat_to_rot,
    reference_at,
    rotor_thrusts,
    spline_through,
)
from omega_jax.sim.robot import GRAVITY, LIDAR_OFFSET, RobotConfig, robot_xml, wheel_wrench
from omega_jax.sim.rotor_power import EnergyConfig, power
from omega_jax.sim.simulator import (
    MODES,
    Sim,
    SimConfig,
    SimState,
    Trace,
    make_sim,
    reset,
    robot_pose,
    rollout,
    sample_layouts,
    scene,
    step,
    world_model,
)
from omega_jax.sim.worlds import (
    CLASS_NAMES,
    FLOOR,
    MOVER,
    REMISSION,
    RING,
    WALL,
    Layout,
    WorldConfig,
    WorldTables,
    apply_layout,
    layout_into_mujoco,
    mover_state,
    sample_layout,
    scene_from_poses,
    world_config,
    world_tables,
    world_xml,
)

__all__ = [
    "control", "robot", "rotor_power", "simulator", "worlds", "CLASS_NAMES", "ControlConfig", "EnergyConfig", "FLOOR",
    "GRAVITY", "LIDAR_OFFSET", "Layout", "MODES", "MOVER", "REMISSION", "RING", "Reference", "RobotConfig", "Sim",
    "SimConfig", "SimState", "Spline", "Trace", "WALL", "WorldConfig", "WorldTables", "apply_layout", "desired_force",
    "layout_into_mujoco", "make_sim", "mix", "mixer_matrix", "mover_state", "power", "quat_to_rot", "reference_at",
    "reset", "robot_pose", "robot_xml", "rollout", "rotor_thrusts", "sample_layout", "sample_layouts", "scene",
    "scene_from_poses", "spline_through", "step", "wheel_wrench", "world_config", "world_model", "world_tables",
    "world_xml",
]
