"""The protocol's planning problems recorded from runs and the paired timing of both planners on them."""

import types

import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.evaluation import protocol
from omega_jax.loop import LoopConfig, config, replan, state

SHAPE = LoopConfig().map.shape


def _problems(n: int, seed: int = 0) -> state.PlanProblem:
    """n problems in an empty local map with a random block, start and goal 2 m apart inside it."""
    rng = np.random.default_rng(seed)
    occ = np.zeros((n,) + SHAPE, bool)
    for i in range(n):
        x = rng.integers(25, 35)
        occ[i, x:x + 3, 20:44, :20] = True
    origin = np.zeros((n, 3), np.float32)
    start = np.tile([1.5, 3.2, 0.3], (n, 1)).astype(np.float32)
    goal = start + np.array([3.5, rng.uniform(-0.5, 0.5), 0.0], np.float32)
    zeros = np.zeros((n, 3), np.float32)
    return state.PlanProblem(jnp.asarray(occ), jnp.asarray(origin), jnp.asarray(start), jnp.asarray(zeros),
                             jnp.asarray(zeros), jnp.asarray(goal), jnp.asarray(zeros), None)


def _world(outcome, replans, problems):
    return types.SimpleNamespace(outcome=np.asarray(outcome), stats=types.SimpleNamespace(replans=np.asarray(replans)),
                                 problem=problems)


def test_recorder_keeps_the_last_problem_of_each_world_that_planned_while_running():
    before_problems, after_problems = _problems(4, seed=1), _problems(4, seed=2)
    rec = protocol._ProblemRecorder()
    # World 0 planned while running, 1 did not plan, 2 had ended before the chunk, 3 planned.
    rec(_world([state.RUNNING, state.RUNNING, state.SUCCESS, state.RUNNING], [1, 2, 3, 0], before_problems),
        _world([state.RUNNING, state.RUNNING, state.SUCCESS, state.COLLISION], [4, 2, 5, 1], after_problems))
    assert len(rec.problems) == 2
    stacked = protocol._ProblemRecorder.stack(rec.problems, SHAPE)
    for got, w in zip(range(2), (0, 3)):
        np.testing.assert_array_equal(np.asarray(stacked.occupancy[got]), np.asarray(after_problems.occupancy[w]))
        np.testing.assert_array_equal(np.asarray(stacked.goal[got]), np.asarray(after_problems.goal[w]))
    assert stacked.movers is None


def test_paired_planning_time_times_both_planners_on_the_same_problems():
    rec = protocol._ProblemRecorder()
    problems = _problems(3)
    rec(_world([state.RUNNING] * 3, [0] * 3, problems), _world([state.RUNNING] * 3, [1] * 3, problems))
    args = protocol.ProtocolConfig(paired_problems=2)
    row = protocol.paired_planning_time(args, "static", rec.problems)
    assert row["world"] == "static" and row["problems"] == 2
    agr, esdf = (np.asarray(row["times_ms"][p]) for p in ("agr", "esdf"))
    assert agr.shape == esdf.shape == (2,) and np.all(agr > 0) and np.all(esdf > 0)
    assert row["speedup"] == pytest.approx(1 - np.median(agr) / np.median(esdf))
    # The per-method latency column: the planner as the loop calls it, per plan. One problem: the loop's planner
    # at the default batching is then the program the AGR timing above compiled.
    assert 0 < replan.planning_latency(LoopConfig(), protocol._ProblemRecorder.stack(rec.problems[:1], SHAPE)) < np.inf
    assert protocol.paired_planning_time(protocol.ProtocolConfig(paired_problems=0), "static", rec.problems) is None
    assert protocol.paired_planning_time(args, "static", []) is None


def test_reference_latency_model_gives_each_method_its_latencies(monkeypatch):
    monkeypatch.setitem(protocol.REFERENCE_PLANNER_S, "agr", 0.004)
    monkeypatch.setitem(protocol.REFERENCE_PLANNER_S, "esdf", 0.04)
    args = protocol.ProtocolConfig(latency_model="reference")
    lat = {m: protocol.method_latency(args, *protocol.METHODS[m]) for m in protocol.METHODS}
    assert lat["omega"].perception == pytest.approx(1 / 22.1) and lat["omega"].planner == 0.004
    assert lat["agr"].perception == 0.0 and lat["esdf"].planner == 0.04
    assert lat["agr_oracle"].perception == lat["omega"].perception  # the oracle as fast as OccMamba
    cfg = protocol.loop_config(args, "static", "esdf", "network")
    assert cfg.latency.planner == 0.04 and cfg.latency.perception == pytest.approx(1 / 22.1)
    assert "omega: perception 45.2 ms, planner 4.0 ms" in protocol.latency_description(args, ("omega", "agr"))
    none = protocol.ProtocolConfig()
    assert protocol.loop_config(none, "static", "agr", "network").latency == LoopConfig().latency
    with pytest.raises(SystemExit, match="--loop.latency"):
        protocol.check_args(protocol.ProtocolConfig(
            latency_model="reference", loop=LoopConfig(latency=config.LatencyConfig(planner=0.1))))
    with pytest.raises(SystemExit, match="no published frame rate"):
        protocol.check_args(protocol.ProtocolConfig(latency_model="reference", perception="ssc_rs"))


def test_paper_protocol_starts_from_the_robots_own_senses_and_flags_override():
    paper = protocol.parse_args(["--protocol", "paper"])
    assert paper.loop == config.ROBOT_SENSES and paper.latency_model == "reference"
    assert paper.loop.sensing.sensor == config.CAMERA and paper.loop.sensing.noise.active
    assert paper.loop.movers.source == "tracker" and not paper.loop.sim.control.reverse
    assert not protocol.oracle_movers(paper)
    # Every flag overrides the protocol's default, the sensor's subcommand and the mover source among them.
    lidar = protocol.parse_args(["--protocol=paper", "--loop.movers.source", "oracle", "loop.sensing.sensor:lidar",
                                 "--loop.targets.speed", "1.0"])
    assert lidar.loop.sensing.sensor == config.LIDAR and lidar.loop.movers.source == "oracle"
    assert lidar.loop.targets.speed == 1.0 and lidar.loop.sensing.noise == config.ROBOT_SENSES.sensing.noise
    assert protocol.oracle_movers(lidar)
    assert protocol.parse_args([]) == protocol.ProtocolConfig()  # the default protocol: LoopConfig's loop
    with pytest.raises(SystemExit, match="--protocol 'mars'"):
        protocol.protocol_defaults("mars")


def test_labels_name_oracle_movers_in_runs_with_movers():
    both = protocol.ProtocolConfig()  # static and dynamic, the simulator's mover states
    assert protocol.oracle_movers(both)
    assert not protocol.oracle_movers(protocol.ProtocolConfig(worlds=("static",)))  # no movers anywhere
    untracked = LoopConfig(movers=config.MoverConfig(track=False))
    assert not protocol.oracle_movers(protocol.ProtocolConfig(loop=untracked))
    assert protocol.method_label("omega", "occmamba", True) == "OMEGA + oracle movers"
    assert protocol.method_label("agr", None, True) == "AGR-Planner (no perception) + oracle movers"
    assert protocol.method_label("agr_oracle", None) == "AGR-Planner + oracle completion"
    assert protocol.method_label("esdf_occmamba", "sconet") == "ESDF + sconet"
