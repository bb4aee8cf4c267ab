"""Brax environment ``agr_nav``: reach the goal across a world of the simulator, on the MJX backend.

Action (4,) in [-1, 1]: commanded velocity (x, y, z) as a fraction of ``max_speed`` (world frame) and the mode
(> 0 flies, else drives on the wheels, ignoring z). Each env step holds that command for ``substeps`` physics steps
of :mod:`omega_jax.sim.simulator`. Observation: goal offset, velocity, attitude (first two rotation columns), body rates and
height (16 values) followed by the LiDAR point cloud in the robot frame divided by its range (3 per beam).
Reward: progress toward the goal, minus a collision penalty and energy, plus a bonus on arrival. An episode ends on
arrival, collision, non-finite physics or leaving the world.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import omega_jax.sim._mjx  # noqa: F401  # isort: skip  (MJX imported quietly before brax imports it)
from brax import envs
from brax.envs.base import Env, State

from omega_jax.geometry.raycast import Lidar, scan
from omega_jax.sim import simulator, worlds
from omega_jax.sim.control import Reference

__all__ = ["ROBOT_OBS", "EnvConfig", "AGRNavEnv", "install_brax_training_shim"]

ROBOT_OBS = 16


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Simulator, LiDAR, control period, reward weights (SI units: m, m/s, J)."""

    sim: simulator.SimConfig = simulator.SimConfig(world=worlds.world_config("toy"))
    lidar: Lidar = Lidar(n_azimuth=32, n_elevation=4, elevation_deg=(-20.0, 20.0), max_range=6.0)
    substeps: int = 10  # 20 Hz decisions at the default 5 ms physics step
    max_speed: float = 2.0
    goal_radius: float = 0.5
    progress_weight: float = 1.0
    collision_penalty: float = 10.0
    energy_weight: float = 1e-3  # per joule
    goal_bonus: float = 10.0


class AGRNavEnv(Env):
    """Point-to-goal navigation of the air-ground robot (brax ``Env`` whose pipeline state is a ``SimState``)."""

    def __init__(self, config: EnvConfig | None = None, world: str | None = None, mode: str | None = None):
        """``world`` / ``mode`` override the config's world kind and simulation mode (handy for ``envs.create``)."""
        config = config or EnvConfig()
        sim_cfg = config.sim
        if world is not None:
            sim_cfg = dataclasses.replace(sim_cfg, world=worlds.world_config(world))
        if mode is not None:
            sim_cfg = dataclasses.replace(sim_cfg, mode=mode)
        self.config = dataclasses.replace(config, sim=sim_cfg)
        self.sim = simulator.make_sim(sim_cfg)

    @property
    def observation_size(self) -> int:
        return ROBOT_OBS + 3 * len(self.config.lidar.directions())

    @property
    def action_size(self) -> int:
        return 4

    @property
    def backend(self) -> str:
        return "mjx"

    def _obs(self, s: simulator.SimState) -> jax.Array:
        pos, rot, vel, omega = simulator.robot_pose(s.data)
        cloud = scan(self.config.lidar, simulator.scene(self.sim, s), pos, rot)
        robot = jnp.concatenate([s.layout.goal - pos, vel, rot[:, :2].T.ravel(), omega, pos[2:]])
        return jnp.concatenate([robot, cloud.points.ravel() / self.config.lidar.max_range]).astype(jnp.float32)

    def reset(self, rng: jax.Array) -> State:
        """A new episode in a world with a fresh layout drawn from ``rng``."""
        s = simulator.reset(self.sim, worlds.sample_layout(rng, self.sim.cfg.world, self.sim.cfg.robot))
        zero = jnp.zeros((), jnp.float32)
        metrics = {"progress": zero, "collided": zero, "reached": zero, "energy": zero, "out_of_bounds": zero}
        return State(s, self._obs(s), zero, zero, metrics, {})

    def _reference(self, s: simulator.SimState, action: jax.Array, k: jax.Array) -> Reference:
        cfg = self.config
        a = jnp.clip(action, -1.0, 1.0)
        ground = a[3] <= 0
        vel = jnp.where(ground, a.at[2].set(0.0)[:3], a[:3]) * cfg.max_speed
        pos = s.data.qpos[:3] + vel * (k + 1) * cfg.sim.dt
        pos = jnp.where(ground, pos.at[2].set(cfg.sim.robot.wheel_radius), pos)
        return Reference(pos, vel, jnp.zeros(3), jnp.arctan2(vel[1], vel[0]), ground)

    def step(self, state: State, action: jax.Array) -> State:
        """Hold ``action`` (4,) for ``substeps`` physics steps."""
        cfg = self.config
        s0 = state.pipeline_state

        def body(s, k):
            return simulator.step(self.sim, s, self._reference(s0, action, k)), None

        s, _ = jax.lax.scan(body, s0, jnp.arange(cfg.substeps))
        pos = s.data.qpos[:3]
        progress = jnp.linalg.norm(s0.layout.goal - s0.data.qpos[:3]) - jnp.linalg.norm(s.layout.goal - pos)
        reached = jnp.linalg.norm(s.layout.goal - pos) < cfg.goal_radius
        half = jnp.asarray(cfg.sim.world.half_extent)
        outside = jnp.any(jnp.abs(pos[:2]) > half + 0.5) | (pos[2] > cfg.sim.world.size[2])
        hit = s.collided & ~s0.collided
        reward = (cfg.progress_weight * progress - cfg.collision_penalty * hit - cfg.energy_weight * (s.energy - s0.energy)
                  + cfg.goal_bonus * reached)
        done = reached | s.collided | s.nan | outside
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731 -- identical dtypes in reset and step
        metrics = dict(state.metrics)
        metrics.update(progress=f32(progress), collided=f32(s.collided), reached=f32(reached), energy=f32(s.energy),
                       out_of_bounds=f32(outside))
        return state.replace(pipeline_state=s, obs=self._obs(s), reward=f32(reward), done=f32(done), metrics=metrics)


envs.register_environment("agr_nav", AGRNavEnv)


def install_brax_training_shim() -> None:
    """Let brax 0.14's ``ppo.train`` run on jax >= 0.10, which removed ``jax.device_put_replicated``.

    Opt-in and process-wide (it adds that one function to the ``jax`` module); call it once before training.
    """
    if hasattr(jax, "device_put_replicated"):
        return

    def device_put_replicated(x, devices):
        mesh = jax.sharding.Mesh(np.array(devices), ("d",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d"))
        return jax.tree.map(lambda a: jax.device_put(jnp.stack([a] * len(devices)), sharding), x)

    jax.device_put_replicated = device_put_replicated
