"""The closed loop's configuration: bad values raise errors that name the config and the field; the derived
quantities (ticks, the tracked movers' count) follow the fields."""

import dataclasses

import pytest

from omega_jax.loop import config
from omega_jax.sim import simulator, worlds


def test_config_errors():
    with pytest.raises(ValueError, match="planner_kind"):
        config.LoopConfig(planner_kind="rrt")
    with pytest.raises(ValueError, match="LoopConfig.replan_every"):
        config.LoopConfig(replan_every=0)
    with pytest.raises(ValueError, match="LoopConfig.time_limit"):
        config.LoopConfig(time_limit=0.0)
    with pytest.raises(ValueError, match="BatchingConfig.plan_pool"):
        config.BatchingConfig(plan_pool=-1)
    with pytest.raises(ValueError, match="targets.horizon"):
        config.LoopConfig(targets=config.TargetConfig(horizon=5.0))
    with pytest.raises(ValueError, match="SensingConfig.sensor_steps"):
        config.SensingConfig(sensor_steps=0)
    with pytest.raises(ValueError, match="FusionConfig.obstacle_threshold"):
        config.FusionConfig(obstacle_threshold=1.5)
    with pytest.raises(ValueError, match="FusionConfig.completion"):
        config.FusionConfig(completion="dream")
    with pytest.raises(ValueError, match="FusionConfig.region"):
        config.FusionConfig(region="everywhere")
    with pytest.raises(ValueError, match="MoverConfig.source"):
        config.MoverConfig(source="telepathy")
    cases = [(config.TargetConfig, name) for name in ("clearance", "mover_time", "speed", "unseen_drop")]
    cases += [(config.SafetyConfig, name) for name in ("escape_radius", "evade_time", "evade_height")]
    cases += [(config.MoverConfig, name) for name in ("memory", "horizon", "clearance", "give_way")]
    cases += [(config.FusionConfig, "self_clear"), (config.BatchingConfig, "plan_batch"), (config.LatencyConfig, "planner")]
    for cls, name in cases:
        with pytest.raises(ValueError, match=f"{cls.__name__}.{name}"):
            cls(**{name: -0.1})
    for cls, name in ((config.SafetyConfig, "time"), (config.SafetyConfig, "samples"), (config.MoverConfig, "max_count"),
                      (config.BatchingConfig, "chunk_ticks"), (config.FusionConfig, "perception_every")):
        with pytest.raises(ValueError, match=f"{cls.__name__}.{name}"):
            cls(**{name: 0})


def test_derived_quantities():
    cfg = config.LoopConfig(time_limit=8.05)
    assert cfg.tick_dt == pytest.approx(cfg.sensing.sensor_steps * cfg.sim.dt)
    assert cfg.num_ticks == 81  # a partial last tick still runs
    static = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("static")))
    assert not static.tracks_movers and static.num_planner_movers == 0  # no movers in that world
    dynamic = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")))
    assert dynamic.tracks_movers and dynamic.predicts_movers
    assert dynamic.num_planner_movers == min(dynamic.movers.max_count, dynamic.sim.world.n_movers)
    blind = dataclasses.replace(dynamic, movers=config.MoverConfig(track=False))
    assert not blind.tracks_movers and not blind.predicts_movers
    assert hash(dynamic) == hash(config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic"))))
