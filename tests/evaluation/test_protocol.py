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
    assert protocol.method_label("omega", "occmamba", "oracle") == "OMEGA + oracle movers"
    assert protocol.method_label("agr", None, "oracle") == "AGR-Planner (no perception) + oracle movers"
    assert protocol.method_label("agr_oracle", None) == "AGR-Planner + oracle completion"
    assert protocol.method_label("esdf_occmamba", "sconet") == "ESDF + sconet"
    every = LoopConfig(movers=config.MoverConfig(source="oracle_all"))
    assert protocol.oracle_movers(protocol.ProtocolConfig(loop=every)) == "oracle_all"
    assert protocol.method_label("agr", None, "oracle_all") == "AGR-Planner (no perception) + all movers (oracle)"
    tracked = LoopConfig(movers=config.MoverConfig(source="tracker"))
    assert not protocol.oracle_movers(protocol.ProtocolConfig(loop=tracked))


def _with_movers(problems: state.PlanProblem, seed: int = 3) -> state.PlanProblem:
    """``problems`` with two movers each ((W, 2, 5): x, y, vx, vy, radius), crossing between start and goal."""
    rng = np.random.default_rng(seed)
    n = problems.start_pos.shape[0]
    movers = np.stack([[[rng.uniform(3.5, 4.5), 0.8, 0.0, 0.5, 0.5], [2.5, 5.6, 0.2, -0.4, 0.45]]] * n)
    return problems.replace(movers=jnp.asarray(movers, jnp.float32))


def test_tuned_planner_params_reach_every_methods_loop_and_the_results_meta(tmp_path):
    from omega_jax.evaluation import report
    from omega_jax.planning import save_tuned

    path = save_tuned(tmp_path / "tuned.json", {"solver.lambda_smooth": "2.5", "init_from_guide": False})
    args = protocol.ProtocolConfig(planner_params=str(path))
    protocol.check_args(args)
    loop_planner = LoopConfig().planner
    for planner_kind, completion in set(protocol.METHODS.values()):
        got = protocol.loop_config(args, "dynamic", planner_kind, completion).planner
        assert got.solver.lambda_smooth == 2.5 and got.init_from_guide is False
        assert got.robot_radius == loop_planner.robot_radius and got.solver.check_fraction == loop_planner.solver.check_fraction
    assert protocol.loop_config(protocol.ProtocolConfig(), "static", "agr").planner == loop_planner
    meta = protocol.planner_params_meta(args)
    assert meta == {"file": str(path), "values": {"solver.lambda_smooth": 2.5, "init_from_guide": False}}
    assert protocol.planner_params_meta(protocol.ProtocolConfig()) is None
    line = report.provenance_line({"planner_params": meta, "command": "rollout.py"})
    assert f"planner parameters {path} (solver.lambda_smooth=2.5, init_from_guide=False)" in line


@pytest.mark.parametrize("doc, message", [
    ({"planner_params": {"solver.lambda_smoth": 1.0}}, "--planner-params .*bad.json: solver.lambda_smoth: solver has no field"),
    ({"planner_params": {"robot_radius": "wide"}}, "bad.json: robot_radius='wide': not a float"),
    ({"params": {}}, "bad.json: not a tuned-parameters file"),
    ({"planner_params": {"robot_radius": 3.0}}, "--planner-params .*must stay inside the local map"),
])
def test_bad_planner_params_files_stop_before_anything_runs(tmp_path, doc, message):
    import json

    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(SystemExit, match=message):
        protocol.check_args(protocol.ProtocolConfig(planner_params=str(tmp_path / "bad.json")))
    with pytest.raises(SystemExit, match="missing.json: cannot read"):
        protocol.check_args(protocol.ProtocolConfig(planner_params=str(tmp_path / "missing.json")))


def test_recorded_problems_round_trip_through_the_experiments_file_and_plan_the_same(tmp_path):
    import jax

    from omega_jax.experiments import load_family, load_problems, planner_inputs
    from omega_jax.experiments.families import FamilyConfig
    from omega_jax.planning import PlannerConfig, load_tuned, planner

    static, dynamic = _problems(2, seed=4), _with_movers(_problems(1, seed=5))
    rec = protocol._ProblemRecorder()
    for label, problems in (("agr|static", static), ("omega|dynamic", dynamic)):
        rec.label = label
        n = problems.start_pos.shape[0]
        rec(_world([state.RUNNING] * n, [0] * n, problems), _world([state.RUNNING] * n, [1] * n, problems))
    cfg = LoopConfig()
    args = protocol.ProtocolConfig(save_problems=str(tmp_path / "rec.npz"))
    paths = protocol.write_problems(args, rec.problems)
    assert set(paths) == {"rec.npz", "rec.planner.json"}
    # The planner config beside the file rebuilds the loop's from the experiments' default.
    assert load_tuned(paths["rec.planner.json"], PlannerConfig()) == cfg.planner
    back = load_problems(paths["rec.npz"])
    assert len(load_family(FamilyConfig(kind="recorded", count=0, path=str(paths["rec.npz"])))) == 3
    np.testing.assert_array_equal(back.labels, ["agr|static", "agr|static", "omega|dynamic"])
    np.testing.assert_array_equal(back.resolution.astype(np.float32), np.float32(cfg.map.resolution))
    originals = [jax.tree.map(lambda a, w=w: np.asarray(a[w]), static) for w in range(2)] + [
        jax.tree.map(lambda a: np.asarray(a[0]), dynamic)]
    for i, p in enumerate(originals):
        np.testing.assert_array_equal(back.occupancy[i], p.occupancy)
        for mine, theirs in (("origin", "origin"), ("start", "start_pos"), ("start_vel", "start_vel"),
                             ("start_acc", "start_acc"), ("goal", "goal"), ("goal_vel", "goal_vel")):
            np.testing.assert_array_equal(back.__getattribute__(mine)[i], getattr(p, theirs))
    np.testing.assert_array_equal(back.movers[2], originals[2].movers)
    np.testing.assert_array_equal(back.movers[:2], np.broadcast_to(protocol._NO_MOVER, (2, 2, 5)))
    # The loaded problem plans as the loop's call planned the original (same program, float32 inputs).
    run = jax.jit(planner.plan, static_argnums=7)
    p = originals[2]
    want = run(p.occupancy, p.origin, jnp.float32(cfg.map.resolution), p.start_pos, p.start_vel, p.start_acc, p.goal,
               cfg.planner, p.movers, p.goal_vel)
    occ, origin, res, start, vel, acc, goal, movers, goal_vel = (None if a is None else a[2]
                                                                 for a in planner_inputs(back))
    got = run(occ, origin, res, start, vel, acc, goal, cfg.planner, movers, goal_vel)
    assert int(got.status) == int(want.status) and bool(got.success) == bool(want.success)
    np.testing.assert_allclose(np.asarray(got.control_points), np.asarray(want.control_points), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(float(got.duration), float(want.duration), rtol=1e-5)
