"""Runs made one method at a time pooled into one results folder, with the paired comparisons recomputed."""

import json

import pytest

from omega_jax.evaluation import combine


def _trial(method, seed, outcome):
    success = outcome == "success"
    return {"method": method, "world": "static", "seed": seed, "outcome": outcome, "success": success,
            "moving_time": 10.0 if success else None, "energy": 100.0, "path_length": 1.0, "air_time": 0.0,
            "replans": 1, "planning_ms": 2.0, "collided_with": "wall" if outcome == "collision" else "none"}


def _run(folder, method, outcomes, meta=None):
    folder.mkdir()
    (folder / "trials.json").write_text(json.dumps([_trial(method, i, o) for i, o in enumerate(outcomes)]))
    (folder / "results.json").write_text(json.dumps({"meta": meta or {"command": f"run {method}"}, "rows": []}))
    return folder


def test_combined_runs_are_compared_layout_by_layout(tmp_path):
    a = _run(tmp_path / "a", "AGR-Planner (no perception)", ["success", "collision", "success", "timeout"])
    b = _run(tmp_path / "b", "AGR-Planner (no perception)", ["success", "success", "success", "success"])
    out = tmp_path / "out"
    with pytest.raises(SystemExit, match="comes from two runs"):
        combine.combine(combine.CombineArgs(out=out, runs=(a, b)))
    result = combine.combine(combine.CombineArgs(out=out, runs=(a, b), labels=("tracker", "oracle")))
    assert [r["method"] for r in result["rows"] if r["world"] == "static"] == ["tracker", "oracle"]
    saved = json.loads((out / "results.json").read_text())
    pair = [p for p in saved["paired"] if p["world"] == "static"][0]
    assert (pair["method_a"], pair["method_b"]) == ("tracker", "oracle")
    assert [r["command"] for r in saved["meta"]["runs"]] == ["run AGR-Planner (no perception)"] * 2
    text = (out / "results.md").read_text()
    assert "| tracker | static | 4 | 1 | 0 | 0 | 0 | 1 | 0 |" in text  # failures by cause
    assert len(json.loads((out / "trials.json").read_text())) == 8


def test_combine_names_bad_input(tmp_path):
    with pytest.raises(SystemExit, match="no such file"):
        combine.combine(combine.CombineArgs(out=tmp_path / "o", runs=(tmp_path / "missing",)))
    a = _run(tmp_path / "a", "A", ["success"])
    with pytest.raises(SystemExit, match="--labels: 2 labels for 1 runs"):
        combine.combine(combine.CombineArgs(out=tmp_path / "o", runs=(a,), labels=("x", "y")))


def test_labels_rename_one_method_of_a_run_or_keep_a_runs_own(tmp_path):
    """METHOD=LABEL renames only that method of a run of several (two with ;); - keeps a run's labels; a method the run does not
    hold, or a plain label for a run of several methods, is an error naming the run."""
    a = tmp_path / "a"
    a.mkdir()
    records = [_trial("OMEGA", 0, "success"), _trial("AGR", 0, "collision")]
    (a / "trials.json").write_text(json.dumps(records))
    (a / "results.json").write_text(json.dumps({"meta": {}, "rows": []}))
    b = _run(tmp_path / "b", "OMEGA", ["timeout"])
    result = combine.combine(combine.CombineArgs(out=tmp_path / "o", runs=(a, b), labels=("-", "OMEGA=OMEGA (view)")))
    assert sorted((t["method"], t["outcome"]) for t in result["trials"]) == [
        ("AGR", "collision"), ("OMEGA", "success"), ("OMEGA (view)", "timeout")]
    both = combine.combine(combine.CombineArgs(out=tmp_path / "o", runs=(a,), labels=("OMEGA=X;AGR=Y",)))
    assert sorted(t["method"] for t in both["trials"]) == ["X", "Y"]
    with pytest.raises(SystemExit, match="holds no method 'SCONet'"):
        combine.combine(combine.CombineArgs(out=tmp_path / "o", runs=(a,), labels=("SCONet=x",)))
    with pytest.raises(SystemExit, match="name the method"):
        combine.combine(combine.CombineArgs(out=tmp_path / "o", runs=(a,), labels=("x",)))
