"""Paired comparisons of methods (evaluation.paired) and both success definitions in the summary (evaluation.report):
McNemar's exact p against enumeration and textbook values, Newcombe's interval against a published value and its
coverage on simulated paired trials, matching by (world, seed), the errors on mismatched seeds, the results files."""

import itertools
import json
import math
import random

import numpy as np
import pytest

from omega_jax.evaluation import paired, report


def _trial(method, world, seed, outcome, moving_time=None, energy=None):
    success = outcome == "success"
    return {"method": method, "world": world, "seed": seed, "outcome": outcome, "success": success,
            "moving_time": moving_time if success else None, "energy": energy, "path_length": 1.0,
            "air_time": 0.0, "replans": 1, "planning_ms": 2.0}


# ---------------------------------------------------------------- McNemar


def _mcnemar_by_enumeration(only_a, only_b):
    """Every sign pattern of the n discordant pairs (each favours A or B with probability 1/2): the share of those
    at least as unbalanced as the observed one."""
    n = only_a + only_b
    observed = abs(only_a - only_b)
    extreme = sum(abs(2 * sum(bits) - n) >= observed for bits in itertools.product((0, 1), repeat=n))
    return extreme / 2**n


@pytest.mark.parametrize("only_a, only_b", [(0, 0), (0, 1), (1, 1), (0, 5), (5, 0), (2, 10), (3, 4), (7, 7),
                                            (1, 12), (9, 4)])
def test_mcnemar_exact_matches_enumeration(only_a, only_b):
    assert paired.mcnemar_exact(only_a, only_b) == pytest.approx(_mcnemar_by_enumeration(only_a, only_b), rel=1e-12)


def test_mcnemar_exact_textbook_values():
    # five discordant pairs all one way: 2 / 2^5, the smallest p five pairs can give; six: 2 / 2^6
    assert paired.mcnemar_exact(0, 5) == pytest.approx(0.0625)
    assert paired.mcnemar_exact(6, 0) == pytest.approx(0.03125)
    # Cavo et al. (2012) in Fagerland, Lydersen & Laake, Statistical Analysis of Contingency Tables, ch. 8
    assert paired.mcnemar_exact(6, 16) == pytest.approx(0.052479, abs=5e-7)
    # large n through the upper tail: P(X >= 60 | 100, 1/2) summed directly, doubled
    upper = sum(math.comb(100, k) for k in range(60, 101)) / 2**100
    assert paired.mcnemar_exact(60, 40) == pytest.approx(2 * upper, rel=1e-12)


# ---------------------------------------------------------------- Newcombe's interval


def test_newcombe_interval_published_value():
    # Fagerland et al. (2017) ch. 8, Cavo et al. (2012): 59 both, 6 / 16 discordant, 80 neither
    lo, hi = paired.newcombe_paired_interval(59, 6, 16, 80)
    assert lo == pytest.approx(-0.1186, abs=5e-5) and hi == pytest.approx(-0.0046, abs=5e-5)


def test_newcombe_interval_edge_cases():
    assert all(math.isnan(v) for v in paired.newcombe_paired_interval(0, 0, 0, 0))
    lo, hi = paired.newcombe_paired_interval(20, 0, 0, 0)  # both always succeed: the interval straddles 0
    assert -0.2 < lo < 0 < hi < 0.2
    lo, hi = paired.newcombe_paired_interval(0, 30, 0, 0)  # A always, B never
    assert 0.8 < lo < 1 and hi == 1.0


@pytest.mark.parametrize("n, probs", [(100, (0.55, 0.20, 0.10, 0.15)), (30, (0.80, 0.10, 0.05, 0.05)),
                                      (20, (0.60, 0.20, 0.05, 0.15))])
def test_newcombe_interval_covers_the_true_difference(n, probs):
    """400 simulated experiments of n paired trials with cell probabilities (both, only A, only B, neither)."""
    counts = np.random.default_rng(7).multinomial(n, probs, size=400)
    true = probs[1] - probs[2]
    covered = [lo <= true <= hi for lo, hi in (paired.newcombe_paired_interval(*map(int, c)) for c in counts)]
    assert np.mean(covered) >= 0.93


# ---------------------------------------------------------------- paired rows from trial records


def _two_methods():
    """A and B on 6 seeds of two kinds: hand-picked outcomes with known counts."""
    a = ["success", "success", "success", "timeout", "collision", "success"]
    b = ["success", "collision", "timeout", "success", "collision", "numerical"]
    trials = []
    for world, base in (("static", 0), ("dynamic", 100)):
        for i, (oa, ob) in enumerate(zip(a, b)):
            trials.append(_trial("A", world, base + i, oa, 10.0 + i, 100.0 + i))
            trials.append(_trial("B", world, base + i, ob, 12.0 + i + base / 50, 90.0 + i))
    return trials


def test_paired_rows_counts_and_differences():
    rows = paired.paired_rows(_two_methods())
    assert [(r["method_a"], r["method_b"], r["world"]) for r in rows] == [("A", "B", "static"),
                                                                           ("A", "B", "dynamic"), ("A", "B", "all")]
    static, _, pooled = rows
    assert set(static) == set(paired.PAIRED_COLUMNS)
    # success: both at seed 0; only A at 1, 2, 5; only B at 3; neither at 4
    assert [static[f"success_{k}"] for k in ("both", "only_a", "only_b", "neither")] == [1, 3, 1, 1]
    assert static["success_diff"] == pytest.approx(2 / 6)
    assert static["success_p"] == pytest.approx(paired.mcnemar_exact(3, 1))
    assert static["success_ci_low"] < static["success_diff"] < static["success_ci_high"]
    # collision-free (timeouts count): A fails at 4; B fails at 1, 4, 5
    assert [static[f"collision_free_{k}"] for k in ("both", "only_a", "only_b", "neither")] == [3, 2, 0, 1]
    # moving time and energy over the one layout where both reached the goal (seed 0)
    assert static["moving_time_n"] == 1 and static["moving_time_diff_s"] == pytest.approx(-2.0)
    assert math.isnan(static["moving_time_ci_low_s"])
    assert static["energy_diff_J"] == pytest.approx(10.0)
    assert pooled["pairs"] == 12 and pooled["success_only_a"] == 6 and pooled["moving_time_n"] == 2
    assert pooled["moving_time_diff_s"] == pytest.approx(-3.0)  # -2 s in static, -4 s in dynamic
    assert -4.0 <= pooled["moving_time_ci_low_s"] < -3.0 < pooled["moving_time_ci_high_s"] <= -2.0


def _random_trials(seeds=30):
    """Three methods on the same seeds of two kinds, random outcomes, moving times and energies."""
    rng = random.Random(1)
    return [_trial(m, world, base + i, rng.choice(["success", "success", "timeout", "collision"]),
                   rng.uniform(5, 15), rng.uniform(50, 150))
            for m in ("A", "B", "C") for world, base in (("static", 0), ("dynamic", 100)) for i in range(seeds)]


@pytest.mark.parametrize("shuffle", [random.Random(0).shuffle, list.reverse])
def test_paired_rows_match_by_seed_not_order(shuffle):
    trials = _random_trials()
    shuffled = trials[:]
    shuffle(shuffled)
    order = {"A": 0, "B": 1, "C": 2}  # the methods' order of appearance decides A - B; keep it
    shuffled.sort(key=lambda t: order[t["method"]])

    def by_world(rows):
        return sorted(rows, key=lambda r: (r["method_a"], r["method_b"], r["world"]))

    expected = by_world(paired.paired_rows(trials))
    assert len(expected) == 9 and min(r["moving_time_n"] for r in expected) >= 3
    assert by_world(paired.paired_rows(shuffled)) == expected


def test_paired_rows_one_method_gives_none():
    assert paired.paired_rows([t for t in _two_methods() if t["method"] == "A"]) == []


@pytest.mark.parametrize("drop, message", [
    (lambda t: t["method"] == "B" and t["seed"] == 3, "method 'B', world 'static' lacks the seeds \\[3\\]"),
    (lambda t: t["method"] == "A" and t["seed"] == 104, "method 'A', world 'dynamic' lacks the seeds \\[104\\]"),
])
def test_paired_rows_reject_mismatched_seeds(drop, message):
    with pytest.raises(ValueError, match=message):
        paired.paired_rows([t for t in _two_methods() if not drop(t)])


def test_paired_rows_compare_only_the_kinds_both_methods_ran():
    rows = paired.paired_rows([t for t in _two_methods() if not (t["method"] == "B" and t["world"] == "dynamic")])
    assert [r["world"] for r in rows] == ["static"]


def test_paired_rows_reject_a_repeated_seed():
    trials = _two_methods() + [_trial("A", "static", 2, "success", 1.0, 1.0)]
    with pytest.raises(ValueError, match="method 'A', world 'static': seed 2 appears more than once"):
        paired.paired_rows(trials)


# ---------------------------------------------------------------- the summary and the files


def test_summarize_counts_both_success_definitions():
    outcomes = ["success", "success", "timeout", "timeout", "collision", "numerical", "success"]
    trials = [_trial("A", "toy", i, o, 5.0, 50.0) for i, o in enumerate(outcomes)]
    (row,) = report.summarize(trials)
    assert set(row) == set(report.COLUMNS)
    assert row["successes"] == 3 and row["collision_free"] == 5
    assert row["collision_free_rate"] == pytest.approx(5 / 7)
    assert (row["collision_free_ci_low"], row["collision_free_ci_high"]) == report.wilson_interval(5, 7)
    assert (row["ci_low"], row["ci_high"]) == report.wilson_interval(3, 7)
    assert row["collisions"] == 1 and row["timeouts"] == 2 and row["numerical"] == 1
    table = report.markdown_table([row])
    assert "success: goal, no collision (95% CI)" in table and "| 43% [16, 75] | 71% [36, 92] |" in table


def test_write_results_adds_the_paired_table(tmp_path):
    trials = _two_methods()
    rows = report.summarize(trials)
    report.write_results(rows, trials, tmp_path, {"device": "cpu"})
    data = json.loads((tmp_path / "results.json").read_text())
    assert set(data) == {"meta", "rows", "paired", "planning_time_paired"} and len(data["rows"]) == len(rows)
    assert data["planning_time_paired"] == []
    assert [r["world"] for r in data["paired"]] == ["static", "dynamic", "all"]
    assert data["paired"][0]["moving_time_ci_low_s"] is None  # NaN written as null
    text = (tmp_path / "results.md").read_text()
    assert text.index("| method | world |") < text.index("| A | B | world |") < text.index("Run on: device cpu")
    assert "| A | B | static | 6 | 1 / 3 / 1 / 1 | +33 [" in text
    lone = [t for t in trials if t["method"] == "A"]
    report.write_results(report.summarize(lone), lone, tmp_path, {})
    assert json.loads((tmp_path / "results.json").read_text())["paired"] == []
    assert "| A | B |" not in (tmp_path / "results.md").read_text()


# ---------------------------------------------------------------- paired planning times


def test_paired_speedup_of_known_times():
    b = np.linspace(10.0, 30.0, 41)
    a = 0.1 * b  # A takes a tenth of B's time on every problem
    row = paired.paired_speedup(a, b)
    assert row["problems"] == 41 and row["median_b_ms"] == pytest.approx(20.0)
    assert row["speedup"] == pytest.approx(0.9) and row["median_ratio"] == pytest.approx(0.1)
    assert row["speedup_lo"] == pytest.approx(0.9) and row["speedup_hi"] == pytest.approx(0.9)
    noisy = a * np.random.default_rng(0).uniform(0.5, 1.5, a.size)
    row = paired.paired_speedup(noisy, b)
    assert row["speedup_lo"] < row["speedup"] < row["speedup_hi"] and row == paired.paired_speedup(noisy, b)
    with pytest.raises(ValueError, match="equal-length"):
        paired.paired_speedup(a[:3], b)
    with pytest.raises(ValueError, match="finite"):
        paired.paired_speedup(np.full(3, np.nan), np.ones(3))


def test_write_results_adds_the_planning_time_table(tmp_path):
    row = {"world": "static", **paired.paired_speedup([1.0, 2.0, 1.5], [10.0, 30.0, 20.0]),
           "times_ms": {"agr": [1.0, 2.0, 1.5], "esdf": [10.0, 30.0, 20.0]}}
    trials = [_trial("A", "static", 0, "success", 10.0, 1.0)]
    report.write_results(report.summarize(trials), trials, tmp_path, {"command": "test"}, [row])
    text = (tmp_path / "results.md").read_text()
    assert "| static | 3 | 1.50 | 20.00 | 92.5% [" in text
    saved = json.loads((tmp_path / "results.json").read_text())["planning_time_paired"]
    assert saved[0]["times_ms"]["esdf"] == [10.0, 30.0, 20.0]


def test_failures_by_cause():
    trials = [_trial("A", "static", i, o) for i, o in enumerate(["success", "collision", "collision", "timeout",
                                                                   "numerical", "collision"])]
    for t, hit in zip(trials, ["none", "wall", "mover", "none", "none", None]):
        t["collided_with"] = hit
    assert [report.failure_cause(t) for t in trials] == [None, "collision: wall", "collision: mover", "timeout",
                                                         "numerical", "collision: other"]
    table = report.failure_table(trials)
    assert "| A | static | 6 | 1 | 0 | 1 | 1 | 1 | 1 |" in table
