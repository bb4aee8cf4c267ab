"""The brax environment: registry, brax's training wrappers, termination and rewards, the PPO shim."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import omega_jax.sim._mjx  # noqa: F401  # isort: skip  (MJX imported quietly before brax imports it)
from brax import envs
from brax.envs.wrappers import training

from omega_jax.sim import brax_env as agr_env

BATCH = 2
EPISODE = 3


@pytest.fixture(scope="module")
def wrapped():
    e = envs.create("agr_nav", episode_length=EPISODE, action_repeat=1, auto_reset=True, batch_size=BATCH)
    return e, jax.jit(e.reset), jax.jit(e.step)


def test_registered_and_wrapped_by_brax(wrapped):
    e, _, _ = wrapped
    assert isinstance(envs.get_environment("agr_nav"), agr_env.AGRNavEnv)
    assert isinstance(e, training.AutoResetWrapper)
    assert isinstance(e.env, training.VmapWrapper) and isinstance(e.env.env, training.EpisodeWrapper)
    assert e.backend == "mjx" and e.action_size == 4


def test_reset_and_step_under_wrappers(wrapped):
    e, reset, step = wrapped
    state = reset(jax.random.key(0))
    assert state.obs.shape == (BATCH, e.observation_size)
    # Each env has its own layout.
    walls = np.asarray(state.pipeline_state.layout.wall_xy)
    assert np.abs(walls[0] - walls[1]).min() > 0
    # Same dtypes (and weak types) after reset and step, so jit(step) compiles once (design/sim.md 3).
    action = jnp.tile(jnp.array([0.5, 0.0, 0.0, -1.0]), (BATCH, 1))
    nxt = step(state, action)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(nxt)):
        assert a.dtype == b.dtype and a.shape == b.shape and a.weak_type == b.weak_type
    assert np.all(np.isfinite(np.asarray(nxt.obs))) and np.all(np.isfinite(np.asarray(nxt.reward)))
    # Driving toward the goal (start faces it) makes progress.
    assert np.all(np.asarray(nxt.metrics["progress"]) > 0)
    # EpisodeWrapper truncates after EPISODE steps; AutoResetWrapper brings back the first state.
    for _ in range(EPISODE - 1):
        nxt = step(nxt, action)
    assert np.all(np.asarray(nxt.done) == 1) and np.all(np.asarray(nxt.info["truncation"]) == 1)
    np.testing.assert_array_equal(np.asarray(nxt.pipeline_state.data.qpos), np.asarray(state.pipeline_state.data.qpos))
    np.testing.assert_array_equal(np.asarray(nxt.obs), np.asarray(state.obs))


def test_collision_and_arrival_end_the_episode(wrapped):
    e, reset, step = wrapped
    state = reset(jax.random.key(1))
    ps = state.pipeline_state
    wall = ps.layout.wall_xy[0, 0]
    # World 0 is put inside a wall, world 1 next to its goal.
    qpos = ps.data.qpos.at[0, :2].set(wall).at[1, :2].set(ps.layout.goal[1, :2] + jnp.array([-0.1, 0.0]))
    state = state.replace(pipeline_state=ps.replace(data=ps.data.replace(qpos=qpos)))
    nxt = step(state, jnp.zeros((BATCH, 4)))
    m = {k: np.asarray(v) for k, v in nxt.metrics.items()}
    assert m["collided"][0] == 1 and m["reached"][1] == 1 and m["collided"][1] == 0
    assert np.all(np.asarray(nxt.done) == 1)
    reward = np.asarray(nxt.reward)
    assert reward[0] < -5 and reward[1] > 5


def test_ppo_shim_provides_device_put_replicated():
    agr_env.install_brax_training_shim()
    x = {"w": jnp.arange(3.0)}
    out = jax.device_put_replicated(x, jax.devices())
    assert out["w"].shape == (len(jax.devices()), 3)
    np.testing.assert_array_equal(np.asarray(out["w"][0]), np.arange(3.0))


@pytest.mark.slow
def test_brax_ppo_trains_on_agr_nav():
    from brax.training.agents.ppo import train as ppo

    agr_env.install_brax_training_shim()
    make_policy, params, metrics = ppo.train(
        environment=envs.get_environment("agr_nav"), num_timesteps=256, episode_length=8, num_envs=4,
        batch_size=4, num_minibatches=1, unroll_length=4, num_updates_per_batch=1, num_evals=2, num_eval_envs=4,
        seed=0,
    )
    assert np.isfinite(float(metrics["eval/episode_reward"]))
    policy = make_policy(params, deterministic=True)
    action, _ = policy(jnp.zeros((1, agr_env.AGRNavEnv().observation_size)), jax.random.key(0))
    assert action.shape == (1, 4)
