"""Statistics of closed-loop trials: the two success definitions, Wilson intervals and paired comparisons of
methods on the same layouts (pure numpy and ``math``).

Every method of a protocol runs the same seeded layouts of each world kind, so two methods' trials pair up by
(world, seed) and their difference is measured within layouts, free of the layout-to-layout variation both share
(two independent success rates' intervals may overlap where the paired one excludes 0). For each pair of methods
A, B (in order of appearance) and each world kind, plus ``all`` (every kind pooled) when there are several,
:func:`paired_rows` gives:

* per success definition (:data:`DEFINITIONS`): the 2 x 2 counts of layouts where both succeed, only A, only B,
  neither; the difference of success rates A - B with Newcombe's 95 % interval for paired proportions
  (:func:`newcombe_paired_interval`, the square-and-add "method 10" of Newcombe 1998: Wilson intervals of both
  rates combined with their estimated correlation; closed form, so deterministic, and close to nominal coverage
  even with few discordant pairs or rates near 0 or 1, where the Wald interval fails); McNemar's exact two-sided
  p-value (:func:`mcnemar_exact`: the binomial test of the discordant pairs);
* the paired difference A - B of moving time (s) and energy (J) over the layouts where both succeed (goal reached),
  its mean, a paired bootstrap 95 % percentile interval (:func:`bootstrap_mean_interval`, fixed seed) and n.

Trials are matched by (world, seed), not by their order; two methods whose seeds of a world kind differ (missing,
extra or repeated) raise a ValueError naming the method and world.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

from omega_jax.stats.bootstrap import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, bootstrap_interval, bootstrap_mean_interval

__all__ = ["BOOTSTRAP_RESAMPLES", "BOOTSTRAP_SEED", "DEFINITIONS", "PAIRED_COLUMNS", "bootstrap_interval",
           "bootstrap_mean_interval", "match_trials", "paired_speedup", "mcnemar_exact", "newcombe_paired_interval", "paired_markdown_table", "paired_row",
           "paired_rows", "succeeded", "wilson_interval"]

DEFINITIONS = ("success", "collision_free")
_Z95 = 1.959964  # standard normal 97.5 % quantile
_CONTINUOUS = (("moving_time", "s"), ("energy", "J"))

# The keys of a paired_row: per definition d: d_both, d_only_a, d_only_b, d_neither (layout counts), d_diff,
# d_ci_low, d_ci_high (rate A - B and its interval, fractions), d_p (McNemar); per metric: mean, interval, n.
PAIRED_COLUMNS = ("method_a", "method_b", "world", "pairs") + tuple(
    f"{d}_{k}" for d in DEFINITIONS for k in ("both", "only_a", "only_b", "neither", "diff", "ci_low", "ci_high", "p")
) + tuple(f"{m}_{k}" for m, u in _CONTINUOUS for k in (f"diff_{u}", f"ci_low_{u}", f"ci_high_{u}", "n"))


def succeeded(trial: dict, definition: str) -> bool:
    """Whether a trial record succeeded under ``definition``:

    * ``success``: the goal was reached without collision (the record's ``success``; outcome ``success``);
    * ``collision_free``: the trial neither collided nor failed numerically (outcome ``success`` or ``timeout``): a
      timeout counts as collision-free. This is the paper's success rate, which counts collisions only.
    """
    if definition == "success":
        return bool(trial["success"])
    if definition == "collision_free":
        return trial["outcome"] not in ("collision", "numerical")
    raise ValueError(f"success definition {definition!r}: choose from {DEFINITIONS}")


def wilson_interval(successes: int, trials: int, z: float = _Z95) -> tuple[float, float]:
    """95% (by default) Wilson score interval of a binomial proportion; (nan, nan) for no trials."""
    if trials <= 0:
        return math.nan, math.nan
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """McNemar's exact two-sided p-value: under "no difference" each of the ``only_a + only_b`` discordant pairs
    favours A with probability 1/2, and p = min(1, 2 P(Binomial(only_a + only_b, 1/2) <= min(only_a, only_b)));
    1.0 without discordant pairs."""
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)


def newcombe_paired_interval(both: int, only_a: int, only_b: int, neither: int,
                             z: float = _Z95) -> tuple[float, float]:
    """95% (by default) interval of the difference p_A - p_B of two success rates measured on the same n =
    both + only_a + only_b + neither layouts: Newcombe's (1998) square-and-add method 10. With Wilson intervals
    (l_A, u_A) and (l_B, u_B) of the two rates and phi their correlation estimated from the 2 x 2 table (with
    Newcombe's continuity correction: ad - bc > n/2 shrinks by n/2, 0 <= ad - bc <= n/2 gives 0; 0 when a margin
    is empty), lower = D - sqrt((p_A - l_A)^2 - 2 phi (p_A - l_A)(u_B - p_B) + (u_B - p_B)^2) and upper likewise;
    clipped to [-1, 1]; (nan, nan) for n = 0."""
    n = both + only_a + only_b + neither
    if n == 0:
        return math.nan, math.nan
    a_wins, b_wins = both + only_a, both + only_b
    pa, pb = a_wins / n, b_wins / n
    la, ua = wilson_interval(a_wins, n, z)
    lb, ub = wilson_interval(b_wins, n, z)
    margins = a_wins * (n - a_wins) * b_wins * (n - b_wins)
    phi = 0.0
    if margins > 0:
        cross = both * neither - only_a * only_b
        phi = (cross - n / 2 if cross > n / 2 else min(cross, 0)) / math.sqrt(margins)
    d = pa - pb
    lower = d - math.sqrt(max(0.0, (pa - la) ** 2 - 2 * phi * (pa - la) * (ub - pb) + (ub - pb) ** 2))
    upper = d + math.sqrt(max(0.0, (ua - pa) ** 2 - 2 * phi * (ua - pa) * (pb - lb) + (pb - lb) ** 2))
    return max(-1.0, lower), min(1.0, upper)


def _speedup(times: np.ndarray, axis: int = 0) -> np.ndarray:
    """1 - median(A) / median(B) of paired times (..., 2) along ``axis``."""
    med = np.median(times, axis=axis)
    return 1.0 - med[..., 0] / med[..., 1]


def paired_speedup(a_ms: Sequence[float], b_ms: Sequence[float]) -> dict:
    """How much faster A is than B on the same problems (times in ms, one pair per problem): medians, the speed-up
    1 - median(A) / median(B) with its paired bootstrap 95% interval (problems resampled), and the median of the
    per-problem ratios A / B."""
    a, b = np.asarray(a_ms, float), np.asarray(b_ms, float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired_speedup needs two equal-length 1-D time lists, got shapes {a.shape} and {b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(b > 0)):
        raise ValueError("paired_speedup: times must be finite and B's positive")
    pairs = np.stack([a, b], -1)
    lo, hi = bootstrap_interval(pairs, _speedup)
    return {"problems": int(a.size), "median_a_ms": float(np.median(a)), "median_b_ms": float(np.median(b)),
            "speedup": float(_speedup(pairs)) if a.size else math.nan, "speedup_lo": lo, "speedup_hi": hi,
            "median_ratio": float(np.median(a / b)) if a.size else math.nan}


def _by_seed(trials: list[dict], method: str, world: str) -> dict[int, dict]:
    out = {}
    for t in trials:
        if t["method"] == method and t["world"] == world:
            if t["seed"] in out:
                raise ValueError(f"method {method!r}, world {world!r}: seed {t['seed']} appears more than once")
            out[t["seed"]] = t
    return out


def match_trials(trials: list[dict], method_a: str, method_b: str, world: str) -> list[tuple[dict, dict]]:
    """The (A, B) record pairs of one world kind (``all``: every kind either method ran), matched by (world, seed)
    and sorted by it; a ValueError naming the method and world when the two methods' seeds differ."""
    kinds = [world] if world != "all" else list(dict.fromkeys(t["world"] for t in trials
                                                              if t["method"] in (method_a, method_b)))
    pairs = []
    for kind in kinds:
        a, b = _by_seed(trials, method_a, kind), _by_seed(trials, method_b, kind)
        for mine, other, theirs in ((a, b, method_b), (b, a, method_a)):
            missing = sorted(set(mine) - set(other))
            if missing:
                shown = missing[:5] + (["..."] if len(missing) > 5 else [])
                raise ValueError(f"paired comparison of {method_a!r} and {method_b!r}: method {theirs!r}, world "
                                 f"{kind!r} lacks the seeds {shown} ({len(missing)} of {len(mine)}) that the other ran")
        pairs += [(a[s], b[s]) for s in a]
    return sorted(pairs, key=lambda pair: (pair[0]["world"], pair[0]["seed"]))


def _continuous(pairs: list[tuple[dict, dict]], key: str) -> tuple[float, float, float, int]:
    diffs = [ta[key] - tb[key] for ta, tb in pairs
             if ta["success"] and tb["success"] and ta[key] is not None and tb[key] is not None]
    lo, hi = bootstrap_mean_interval(diffs)
    return float(np.mean(diffs)) if diffs else math.nan, lo, hi, len(diffs)


def paired_row(method_a: str, method_b: str, world: str, pairs: list[tuple[dict, dict]]) -> dict:
    """One row of :data:`PAIRED_COLUMNS` from matched (A, B) records: per definition the counts (both, only_a,
    only_b, neither), diff = rate_A - rate_B with its Newcombe interval (ci_low, ci_high) and McNemar's exact p;
    per continuous metric the mean paired difference A - B over layouts where both reached the goal, its bootstrap
    interval and n."""
    row = {"method_a": method_a, "method_b": method_b, "world": world, "pairs": len(pairs)}
    for d in DEFINITIONS:
        wins = [(succeeded(ta, d), succeeded(tb, d)) for ta, tb in pairs]
        both, only_a = wins.count((True, True)), wins.count((True, False))
        only_b, neither = wins.count((False, True)), wins.count((False, False))
        lo, hi = newcombe_paired_interval(both, only_a, only_b, neither)
        row.update({f"{d}_both": both, f"{d}_only_a": only_a, f"{d}_only_b": only_b, f"{d}_neither": neither,
                    f"{d}_diff": (only_a - only_b) / len(pairs) if pairs else math.nan, f"{d}_ci_low": lo,
                    f"{d}_ci_high": hi, f"{d}_p": mcnemar_exact(only_a, only_b)})
    for key, unit in _CONTINUOUS:
        mean, lo, hi, n = _continuous(pairs, key)
        row.update({f"{key}_diff_{unit}": mean, f"{key}_ci_low_{unit}": lo, f"{key}_ci_high_{unit}": hi,
                    f"{key}_n": n})
    return row


def paired_rows(trials: list[dict]) -> list[dict]:
    """:func:`paired_row` for every pair of methods (in order of appearance, A before B) and every world kind both
    ran, plus ``all`` (over those kinds) when there are several; [] for fewer than two methods. A ValueError names
    the method and world when two methods' seeds of a kind differ."""
    rows = []
    methods = list(dict.fromkeys(t["method"] for t in trials))
    for a, b in itertools.combinations(methods, 2):
        ran = [[t["world"] for t in trials if t["method"] == m] for m in (a, b)]
        kinds = [w for w in dict.fromkeys(ran[0]) if w in set(ran[1])]
        shared = [t for t in trials if t["world"] in kinds]
        for world in kinds + (["all"] if len(kinds) > 1 else []):
            rows.append(paired_row(a, b, world, match_trials(shared, a, b, world)))
    return rows


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def _rate_diff(row: dict, d: str) -> str:
    if not _finite(row[f"{d}_diff"]):
        return "-"
    lo, hi = row[f"{d}_ci_low"], row[f"{d}_ci_high"]
    return f"{100 * row[f'{d}_diff']:+.0f} [{100 * lo:+.0f}, {100 * hi:+.0f}]"


def _p(p: float) -> str:
    return "<0.001" if p < 0.001 else f"{p:.3f}"


def _metric_diff(row: dict, key: str, unit: str) -> str:
    mean, lo, hi, n = (row[f"{key}_{k}"] for k in (f"diff_{unit}", f"ci_low_{unit}", f"ci_high_{unit}", "n"))
    if not _finite(mean):
        return "- (n 0)"
    interval = f" [{lo:+.2f}, {hi:+.2f}]" if _finite(lo) else ""
    return f"{mean:+.2f}{interval} (n {n})"


_HEADERS = ("A", "B", "world", "layouts", "success: both / A only / B only / neither",
            "success A - B (pp, 95% CI)", "McNemar p", "collision-free: both / A only / B only / neither",
            "collision-free A - B (pp, 95% CI)", "McNemar p", "moving time A - B (s, 95% CI)", "energy A - B (J, 95% CI)")


def paired_markdown_table(rows: list[dict]) -> str:
    """The paired table as GitHub Markdown: per pair of methods and world, the 2 x 2 counts, the difference of
    success rates in percentage points with its Newcombe interval and McNemar's exact p for each definition, and
    the mean paired differences of moving time and energy (bootstrap intervals; n layouts where both succeed)."""
    lines = ["| " + " | ".join(_HEADERS) + " |", "|" + " --- |" * len(_HEADERS)]
    for r in rows:
        cells = [r["method_a"], r["method_b"], r["world"], str(r["pairs"])]
        for d in DEFINITIONS:
            cells += [" / ".join(str(r[f"{d}_{k}"]) for k in ("both", "only_a", "only_b", "neither")),
                      _rate_diff(r, d), _p(r[f"{d}_p"])]
        cells += [_metric_diff(r, key, unit) for key, unit in _CONTINUOUS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
