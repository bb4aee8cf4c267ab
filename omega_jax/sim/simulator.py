"""MJX simulation of the air-ground robot in the paper's worlds: reset/step of one world, vmapped by callers.

``dynamic`` mode steps MJX with the controllers of :mod:`omega_jax.sim.control` and the wheel model of
:mod:`omega_jax.sim.robot`; ``kinematic`` mode puts the robot exactly on the reference (what the TABV/AGRNav
simulators do) and only updates kinematics. In both modes every step integrates the energy model, checks the
robot's clearance to all obstacles with our own signed distance, and flags non-finite physics (the world is then
frozen at its last finite state, so nothing non-finite reaches sensors or reductions).
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import mujoco

from omega_jax.geometry import primitives
from omega_jax.sim import control, rotor_power, worlds
from omega_jax.sim._mjx import mjx
from omega_jax.sim.control import ControlConfig, Reference, Spline
from omega_jax.sim.robot import RobotConfig, wheel_wrench
from omega_jax.sim.rotor_power import EnergyConfig
from omega_jax.sim.worlds import Layout, WorldConfig, WorldTables

__all__ = ["MODES", "SimConfig", "Sim", "make_sim", "SimState", "sample_layouts", "world_model", "scene",
           "robot_pose", "reset", "step", "Trace", "rollout"]

MODES = ("dynamic", "kinematic")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """World, robot, controller, energy model, physics step (s) and mode (``dynamic`` or ``kinematic``)."""

    world: WorldConfig = WorldConfig()
    robot: RobotConfig = RobotConfig()
    control: ControlConfig = ControlConfig()
    energy: EnergyConfig = EnergyConfig()
    dt: float = 0.005
    mode: str = "dynamic"

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} not in {MODES}")


@dataclasses.dataclass(frozen=True, eq=False)
class Sim:
    """The compiled shared model of a :class:`SimConfig`: C model, MJX model, index tables, initial data."""

    cfg: SimConfig
    mj_model: mujoco.MjModel
    model: mjx.Model
    tables: WorldTables
    data0: mjx.Data


def make_sim(cfg: SimConfig) -> Sim:
    """Build the shared world model of ``cfg`` (once; every world of a batch uses it)."""
    mj_model = mujoco.MjModel.from_xml_string(worlds.world_xml(cfg.world, cfg.robot, cfg.dt))
    return Sim(cfg, mj_model, mjx.put_model(mj_model), worlds.world_tables(cfg.world, mj_model), mjx.make_data(mj_model))


@flax.struct.dataclass
class SimState:
    """One world: MJX data, its layout, time t (s), energy (J) so far, power (W) and rotor thrusts (4,) N of the last
    step, current and minimum clearance (m), the failure flags ``collided`` and ``nan`` (sticky), and
    ``collided_with`` () int32, the semantic class (``worlds.CLASS_NAMES``) of the obstacle of the first collision
    (0: none)."""

    data: mjx.Data
    layout: Layout
    t: jax.Array
    energy: jax.Array
    power: jax.Array
    thrust: jax.Array
    clearance: jax.Array
    min_clearance: jax.Array
    collided: jax.Array
    nan: jax.Array
    collided_with: jax.Array


def sample_layouts(sim: Sim, key: jax.Array, n: int) -> Layout:
    """``n`` independent random layouts (leading axis n)."""
    return jax.vmap(lambda k: worlds.sample_layout(k, sim.cfg.world, sim.cfg.robot))(jax.random.split(key, n))


def world_model(sim: Sim, layout: Layout) -> mjx.Model:
    """The shared model with this world's layout in its (then batched, under vmap) geom/body fields."""
    return worlds.apply_layout(sim.model, sim.tables, sim.cfg.world, layout)


def scene(sim: Sim, state: SimState) -> primitives.Scene:
    """The obstacle scene of the world at ``state.t``."""
    return worlds.scene_from_poses(sim.tables, state.data.geom_xpos, state.data.geom_xmat, sim.model.geom_size)


def robot_pose(data: mjx.Data) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """pos (3,) m, rot (3, 3), world velocity (3,) m/s, body angular velocity (3,) rad/s of the free body."""
    quat = data.qpos[3:7] / jnp.linalg.norm(data.qpos[3:7])
    return data.qpos[:3], control.quat_to_rot(quat), data.qvel[:3], data.qvel[3:6]


def _with_head(vec: jax.Array, head: jax.Array) -> jax.Array:
    """``vec`` with its first len(head) entries replaced (the free joint's part of qpos / qvel).

    Not ``vec.at[:n].set(head)``: where n is the whole length (the robot alone has qpos (7,), qvel (6,)) that is
    an update of the whole array, which under vmap and shard_map crashes the XLA CPU compiler (jax 0.11.2)."""
    return jnp.concatenate([head, vec[head.shape[0]:]])


def _yaw_qpos(pos, yaw):
    zero = jnp.zeros_like(yaw)
    return jnp.concatenate([pos, jnp.stack([jnp.cos(yaw / 2), zero, zero, jnp.sin(yaw / 2)])])


def _with_safety(sim: Sim, state: SimState, data: mjx.Data, thrusts: jax.Array) -> SimState:
    """Advance the bookkeeping of a step that produced ``data``: NaN freeze, clearance, energy."""
    bad = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)))
    frozen = bad | state.nan  # once flagged, a world stays where it was last finite
    data = jax.tree.map(lambda old, new: jnp.where(frozen, old, new), state.data, data)
    state = state.replace(data=data)
    clear, cls = primitives.clearance(scene(sim, state), data.qpos[:3], sim.cfg.robot.hull_radius)
    p = jnp.where(frozen, 0.0, rotor_power.power(sim.cfg.energy, thrusts))
    return state.replace(
        t=state.t + sim.cfg.dt,
        energy=state.energy + p * sim.cfg.dt,
        power=p,
        thrust=jnp.where(frozen, 0.0, thrusts),
        clearance=clear,
        min_clearance=jnp.minimum(state.min_clearance, clear),
        collided=state.collided | (clear < 0),
        nan=frozen,
        collided_with=jnp.where(~state.collided & (clear < 0), cls, state.collided_with).astype(jnp.int32),
    )


def reset(sim: Sim, layout: Layout) -> SimState:
    """A world at rest on its wheels at the layout's start, facing the goal, at t = 0."""
    rel = layout.goal - layout.start
    data = sim.data0.replace(
        qpos=_with_head(sim.data0.qpos, _yaw_qpos(layout.start, jnp.arctan2(rel[1], rel[0]))),
        mocap_pos=worlds.mover_state(sim.cfg.world, layout, jnp.asarray(0.0))[0],
    )
    data = mjx.kinematics(world_model(sim, layout), data)
    zero = jnp.asarray(0.0, jnp.float32)
    state = SimState(data, layout, zero, zero, zero, jnp.zeros(4), jnp.asarray(jnp.inf), jnp.asarray(jnp.inf),
                     jnp.asarray(False), jnp.asarray(False), jnp.asarray(0, jnp.int32))
    clear, cls = primitives.clearance(scene(sim, state), layout.start, sim.cfg.robot.hull_radius)
    return state.replace(clearance=clear, min_clearance=clear, collided=clear < 0,
                         collided_with=jnp.where(clear < 0, cls, 0).astype(jnp.int32))


def _dynamic_step(sim: Sim, model: mjx.Model, data: mjx.Data, ref: Reference):
    cfg = sim.cfg
    pos, rot, vel, omega = robot_pose(data)
    thrusts = control.rotor_thrusts(cfg.control, cfg.robot, ref, pos, rot, vel, omega)
    wrench = wheel_wrench(cfg.robot, pos, rot, vel, omega)
    data = data.replace(ctrl=thrusts, xfrc_applied=data.xfrc_applied.at[sim.tables.robot_body].set(wrench))
    return mjx.step(model, data), thrusts


def _kinematic_step(sim: Sim, model: mjx.Model, data: mjx.Data, ref: Reference):
    # Pose := the reference carried to t + dt at constant acceleration (yaw only, as poscmd_2_odom); the thrust
    # for the energy model is what the force law asks for with zero tracking error, shared by the rotors.
    cfg = sim.cfg
    heading = jnp.array([jnp.cos(ref.yaw), jnp.sin(ref.yaw), 0.0])
    force, yaw = control.desired_force(cfg.control, cfg.robot, ref, ref.pos, ref.vel, heading)
    thrusts = jnp.full(4, jnp.linalg.norm(force) / 4)
    pos = ref.pos + cfg.dt * ref.vel + 0.5 * cfg.dt**2 * ref.acc
    data = data.replace(
        qpos=_with_head(data.qpos, _yaw_qpos(pos, yaw)),
        qvel=_with_head(data.qvel, jnp.concatenate([ref.vel + cfg.dt * ref.acc, jnp.zeros(3)])),
        ctrl=thrusts,
    )
    return mjx.kinematics(model, data), thrusts


def step(sim: Sim, state: SimState, ref: Reference) -> SimState:
    """Advance one world by ``sim.cfg.dt`` tracking ``ref`` (the reference at ``state.t``)."""
    model = world_model(sim, state.layout)
    movers = worlds.mover_state(sim.cfg.world, state.layout, state.t + sim.cfg.dt)[0]
    data = state.data.replace(mocap_pos=movers)
    advance = _dynamic_step if sim.cfg.mode == "dynamic" else _kinematic_step
    data, thrusts = advance(sim, model, data, ref)
    return _with_safety(sim, state, data, thrusts)


@flax.struct.dataclass
class Trace:
    """Per-step record of a rollout (leading axis = steps): pos (3,), ref_pos (3,) m, power () W, thrust (4,) N,
    clearance () m."""

    pos: jax.Array
    ref_pos: jax.Array
    power: jax.Array
    thrust: jax.Array
    clearance: jax.Array


def rollout(sim: Sim, state: SimState, spline: Spline, n_steps: int) -> tuple[SimState, Trace]:
    """``n_steps`` steps tracking ``spline`` (time measured from t = 0), as one ``lax.scan``."""

    def body(s, _):
        ref = control.reference_at(spline, s.t)
        s = step(sim, s, ref)
        return s, Trace(s.data.qpos[:3], control.reference_at(spline, s.t).pos, s.power, s.thrust, s.clearance)

    return jax.lax.scan(body, state, None, length=n_steps)

