"""rollout.py end to end on a tiny run (the toy world, two trials, one method; the loop program is the one
test_closed_loop compiles, so the persistent cache serves it) with a tuned-parameters file and its planning
problems saved, and its option errors."""

import json
import re

import pytest

import rollout
from omega_jax.evaluation import video
from omega_jax.loop import LoopConfig
from omega_jax.planning import load_problems, load_tuned, save_tuned

try:
    video.check_renderer()
    RENDERS = True
except RuntimeError:
    RENDERS = False

TINY = ["--worlds", "toy", "--trials", "2", "--methods", "agr", "--perception", "none", "--loop.time-limit", "8",
        "--latency-problems", "0", "--no-progress"]


def test_cli_writes_table_csv_json_and_pngs(tmp_path, capsys):
    videos = ["--videos", "1", "--video-size", "64", "48"] if RENDERS else []
    # A tuned-parameters file of the loop's own value (the same compiled loop) and the recorded problems saved.
    smooth = LoopConfig().planner.solver.lambda_smooth
    tuned = save_tuned(tmp_path / "tuned.json", {"solver.lambda_smooth": smooth})
    saved = ["--planner-params", str(tuned), "--save-problems", str(tmp_path / "problems.npz")]
    result = rollout.main(TINY + ["--out", str(tmp_path)] + videos + saved)
    printed = capsys.readouterr().out
    assert "| AGR-Planner (no perception) + oracle movers | toy | 2 |" in printed  # the toy world has movers
    for name in ("results.md", "results.csv", "results.json", "trials.json", "trajectories.npz", "summary.png",
                 "moving_time.png", "trajectories.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert list(tmp_path.glob("local_map_*.png"))
    trials = json.loads((tmp_path / "trials.json").read_text())
    assert len(trials) == 2 and {t["outcome"] for t in trials} <= {"success", "collision", "timeout", "numerical"}
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    assert rows[0]["trials"] == 2 and 0 <= rows[0]["ci_low"] <= rows[0]["success_rate"] <= rows[0]["ci_high"] <= 1
    assert result["meta"]["world_sim_s_per_wall_s"] > 0
    meta = json.loads((tmp_path / "results.json").read_text())["meta"]
    assert meta["planner_params"] == {"file": str(tuned), "values": {"solver.lambda_smooth": smooth}}
    assert f"planner parameters {tuned}" in (tmp_path / "results.md").read_text()
    problems = load_problems(tmp_path / "problems.npz")
    assert len(problems) == meta["saved_problems"]["problems"] > 0 and set(problems.labels) == {"agr|toy"}
    assert problems.occupancy.shape[1:] == LoopConfig().map.shape and problems.movers is not None
    assert load_tuned(tmp_path / "problems.planner.json") == LoopConfig().planner
    if RENDERS:  # one frame per tick of trial 1, up to the tick it ended in
        from PIL import Image

        ended = trials[1]["moving_time"] if trials[1]["success"] else float(TINY[TINY.index("--loop.time-limit") + 1])
        with Image.open(tmp_path / "video_AGR_Planner__no_perception____oracle_movers_toy_1.gif") as gif:
            assert gif.size == (64, 48) and gif.n_frames == round(ended / LoopConfig().tick_dt)


@pytest.mark.parametrize("argv, message", [
    (["--methods", "rrt"], "--methods"),
    (["--worlds", "mars"], "--worlds"),
    (["--perception", "resnet"], "--perception"),
    (["--checkpoint", "/nonexistent/ckpt"], "--checkpoint"),
    (["--perception", "none", "--methods", "omega"], "need a network"),
    (["--perception", "none", "--checkpoint", "."], "drop one of them"),
    (["--methods", "agr", "omega", "agr"], "--methods: \\['agr'\\] given more than once"),
    (["--worlds", "static", "static"], "--worlds: \\['static'\\] given more than once"),
    (["--loop.time-limit", "0"], "LoopConfig.time_limit must be > 0"),
    (["--loop.fusion.obstacle-threshold", "1.5"], "FusionConfig.obstacle_threshold"),
    (["--loop.safety.evade-height", "-0.3"], "SafetyConfig.evade_height"),
    (["--loop.batching.plan-pool", "-1"], "BatchingConfig.plan_pool"),
    (["--loop.planner-kind", "esdf"], "--loop.planner-kind: the protocol sets the planner by method"),
    (["--loop.sim.world.n-walls", "7"], "--loop.sim.world"),
    (["--loop.fusion.completion", "oracle"], "--loop.fusion.completion: the protocol sets it by method"),
    (["--devices", "0"], "--devices"),
    (["--paired-problems", "-1"], "--paired-problems must be >= 0"),
    (["--world-slots", "-1"], "--world-slots must be >= 0"),
    (["--latency-model", "reference", "--loop.latency.planner", "0.1"], "--loop.latency"),
    (["--videos", "2"], "--videos: trial indices \\[2\\]"),
    (["--videos", "0", "--video-size", "8", "8"], "16 pixels"),
    (["--planner-params", "/nonexistent/tuned.json"], "--planner-params /nonexistent/tuned.json: cannot read"),
    (["--save-problems", "problems.txt"], "--save-problems problems.txt: name a .npz file"),
])
def test_cli_rejects_bad_options(argv, message, capsys):
    """Before anything runs: the protocol's checks exit with their message, a config's own checks through tyro
    (status 2, the message on stderr)."""
    with pytest.raises(SystemExit) as exc:
        rollout.main(argv + ["--no-progress"])
    text = capsys.readouterr().err if exc.value.code == 2 else str(exc.value)
    assert re.search(message, " ".join(text.split())), text


def test_wilson_interval():
    from omega_jax.evaluation.report import wilson_interval

    lo, hi = wilson_interval(98, 100)
    assert 0.92 < lo < 0.94 and 0.99 < hi <= 1.0
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
