"""Results of closed-loop rollouts: per-trial records, the summary table (95% Wilson intervals on success rates),
the paired comparisons of methods (:mod:`omega_jax.evaluation.paired`), Markdown / CSV / JSON writers and the
matplotlib figures (PNG).

A trial is a flat dict (:func:`trial_records`): method, world, seed, outcome and the per-trial metrics of
:func:`omega_jax.loop.closed_loop.trial_metrics`. A summary row gives both success definitions of
:func:`paired.succeeded`: ``success`` (goal reached without collision) and ``collision_free`` (no collision and no
numerical failure: timeouts count as collision-free; the paper's success rate). Means of moving time and energy
are over successful trials (a failed trial's time and energy measure how it failed, not the route), the other
means over all trials.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from omega_jax.evaluation import paired, video
from omega_jax.evaluation.paired import wilson_interval
from omega_jax.loop import state
from omega_jax.sim import worlds

__all__ = ["COLUMNS", "PLAN_STATUSES", "LEGEND", "PAIRED_LEGEND", "PLANNING_LEGEND", "FAILURE_CAUSES", "failure_cause", "failure_table", "planning_time_table", "wilson_interval", "trial_records", "summarize",
           "markdown_table", "provenance_line", "write_results", "plot_summary", "plot_moving_time", "draw_layout", "draw_trajectory",
           "plot_trajectories", "plot_local_map"]

COLUMNS = ("method", "world", "trials", "successes", "success_rate", "ci_low", "ci_high", "collision_free",
           "collision_free_rate", "collision_free_ci_low", "collision_free_ci_high", "collisions", "timeouts",
           "numerical", "moving_time_s", "moving_time_std_s", "path_length_m", "energy_J", "air_time_s", "replans",
           "planning_ms")
PLAN_STATUSES = ("ok", "start_in_obstacle", "goal_in_obstacle", "no_path", "not_converged", "off_map")  # planner codes
_INT_METRICS = ("replans", "plan_failures", "guide_plans", "escapes", "nan_plans", "unsafe", "stops", "perceptions",
                "nan_perceptions")


def trial_records(method: str, world: str, seeds: Sequence[int], metrics: dict[str, np.ndarray],
                  planning_ms: float) -> list[dict]:
    """One dict per world of a batch: ``metrics`` from ``loop.closed_loop.trial_metrics``."""
    records = []
    for i, seed in enumerate(seeds):
        rec = {"method": method, "world": world, "seed": int(seed),
               "outcome": state.OUTCOMES[int(metrics["outcome"][i])], "success": bool(metrics["success"][i])}
        for key in ("moving_time", "path_length", "energy", "air_time", "waited", "min_clearance"):
            value = float(metrics[key][i])
            rec[key] = value if math.isfinite(value) else None
        rec.update({key: int(metrics[key][i]) for key in _INT_METRICS})
        rec["plan_statuses"] = dict(zip(PLAN_STATUSES, map(int, metrics["statuses"][i])))
        if "collided_with" in metrics:  # the obstacle class of the first collision ("none" without one)
            rec["collided_with"] = worlds.CLASS_NAMES[int(metrics["collided_with"][i])]
        rec["planning_ms"] = planning_ms
        records.append(rec)
    return records


def _mean(values) -> float:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else math.nan


def _row(method: str, world: str, trials: list[dict]) -> dict:
    n = len(trials)
    wins = [t for t in trials if t["success"]]
    lo, hi = wilson_interval(len(wins), n)
    safe = sum(paired.succeeded(t, "collision_free") for t in trials)
    safe_lo, safe_hi = wilson_interval(safe, n)
    times = [t["moving_time"] for t in wins]
    count = lambda outcome: sum(t["outcome"] == outcome for t in trials)  # noqa: E731
    return {
        "method": method, "world": world, "trials": n, "successes": len(wins),
        "success_rate": len(wins) / n if n else math.nan, "ci_low": lo, "ci_high": hi, "collision_free": safe,
        "collision_free_rate": safe / n if n else math.nan, "collision_free_ci_low": safe_lo,
        "collision_free_ci_high": safe_hi,
        "collisions": count("collision"), "timeouts": count("timeout"), "numerical": count("numerical"),
        "moving_time_s": _mean(times), "moving_time_std_s": float(np.std(times)) if times else math.nan,
        "path_length_m": _mean(t["path_length"] for t in trials), "energy_J": _mean(t["energy"] for t in wins),
        "air_time_s": _mean(t["air_time"] for t in trials), "replans": _mean(t["replans"] for t in trials),
        "planning_ms": _mean(t["planning_ms"] for t in trials),
    }


def summarize(trials: list[dict]) -> list[dict]:
    """Table rows (:data:`COLUMNS`) per method and world (in order of appearance), plus an ``all`` row per method
    when it ran more than one world kind. ``successes`` / ``success_rate`` / ``ci_low`` / ``ci_high``: goal reached
    without collision; ``collision_free`` / ``collision_free_rate`` / ``collision_free_ci_low`` /
    ``collision_free_ci_high``: no collision and no numerical failure, so a timeout counts as collision-free (the
    paper's success rate); both with 95% Wilson intervals."""
    rows = []
    for method in dict.fromkeys(t["method"] for t in trials):
        mine = [t for t in trials if t["method"] == method]
        kinds = list(dict.fromkeys(t["world"] for t in mine))
        rows += [_row(method, w, [t for t in mine if t["world"] == w]) for w in kinds]
        if len(kinds) > 1:
            rows.append(_row(method, "all", mine))
    return rows


def _fmt(row: dict, key: str) -> str:
    v = row[key]
    if isinstance(v, str):
        return v
    if isinstance(v, float) and not math.isfinite(v):
        return "-"
    if key == "success_rate":
        return f"{100 * v:.0f}% [{100 * row['ci_low']:.0f}, {100 * row['ci_high']:.0f}]"
    if key == "collision_free_rate":
        return f"{100 * v:.0f}% [{100 * row['collision_free_ci_low']:.0f}, {100 * row['collision_free_ci_high']:.0f}]"
    return f"{v:.2f}" if isinstance(v, float) else str(v)


_SHOWN = ("method", "world", "trials", "success_rate", "collision_free_rate", "collisions", "timeouts", "numerical",
          "moving_time_s", "path_length_m", "energy_J", "air_time_s", "replans", "planning_ms")
_HEADERS = ("method", "world", "trials", "success: goal, no collision (95% CI)",
            "collision-free: timeouts count (95% CI)", "collision", "timeout", "numerical", "moving time (s)",
            "path (m)", "energy (J)", "air time (s)", "replans", "plan (ms)")


def markdown_table(rows: list[dict]) -> str:
    """The table as GitHub Markdown (both success rates with their Wilson intervals; moving time and energy over
    successful trials)."""
    lines = ["| " + " | ".join(_HEADERS) + " |", "|" + " --- |" * len(_HEADERS)]
    lines += ["| " + " | ".join(_fmt(r, k) for k in _SHOWN) + " |" for r in rows]
    return "\n".join(lines)


def provenance_line(meta: dict) -> str:
    """One line naming what the table depends on: device, instruction set, jax, commit, latency model, tuned planner
    parameters and command (from the keys of ``machine.machine_info`` and the protocol's in ``meta``; absent keys
    are left out)."""
    tuned = meta.get("planner_params")
    if tuned:
        meta = meta | {"planner_params": f"{tuned['file']} ("
                       + ", ".join(f"{k}={v}" for k, v in tuned["values"].items()) + ")"}
    parts = [f"{label} {meta[key]}" for label, key in (("device", "device"), ("instruction set", "isa_used"),
                                                        ("jax", "jax"), ("commit", "commit"),
                                                        ("latency model", "latency_model"),
                                                        ("planner parameters", "planner_params"), ("command", "command"))
             if meta.get(key)]
    return "Run on: " + "; ".join(parts) if parts else ""


def _clean(value):
    return None if isinstance(value, float) and not math.isfinite(value) else value


LEGEND = ("success: goal reached without collision; collision-free: no collision and no numerical failure "
          "(a timeout counts as collision-free: the paper's success rate). Moving time and energy: means over "
          "successful trials.")
PAIRED_LEGEND = ("Paired comparisons on the same layouts (matched by world and seed), A - B: counts of layouts "
                 "where both / only A / only B / neither succeed, the difference of rates in percentage points with "
                 "Newcombe's 95% interval for paired proportions, McNemar's exact two-sided p; moving time and "
                 "energy: mean paired difference over the n layouts where both reached the goal, paired bootstrap "
                 f"95% interval ({paired.BOOTSTRAP_RESAMPLES} resamples, seed {paired.BOOTSTRAP_SEED}).")


def planning_time_table(planning_paired: list[dict]) -> str:
    """The paired planning-time comparison (rows of ``protocol.paired_planning_time``) as GitHub Markdown."""
    lines = [("| world | problems | AGR-Planner median (ms) | ESDF median (ms) | AGR faster by (95% CI) | "
              "median per-problem ratio AGR / ESDF |"), "| --- | --- | --- | --- | --- | --- |"]
    for r in planning_paired:
        lines.append(f"| {r['world']} | {r['problems']} | {r['median_a_ms']:.2f} | {r['median_b_ms']:.2f} | "
                     f"{100 * r['speedup']:.1f}% [{100 * r['speedup_lo']:.1f}, {100 * r['speedup_hi']:.1f}] | "
                     f"{r['median_ratio']:.3f} |")
    return "\n".join(lines)


PLANNING_LEGEND = ("Planning time paired: AGR-Planner and the ESDF planner (its ESDF built inside each call) "
                   "timed one call each on the same planning problems, drawn from those every method's runs "
                   "recorded; medians over problems, speed-up = 1 - median(AGR) / median(ESDF) with a paired "
                   "bootstrap 95% interval over problems.")


FAILURE_CAUSES = ("collision: wall", "collision: ring", "collision: mover", "collision: other", "timeout",
                  "numerical")


def failure_cause(trial: dict) -> str | None:
    """A failed trial record's cause (one of :data:`FAILURE_CAUSES`), None for a success."""
    if trial["outcome"] == "success":
        return None
    if trial["outcome"] != "collision":
        return trial["outcome"]
    hit = trial.get("collided_with")
    return f"collision: {hit}" if hit in ("wall", "ring", "mover") else "collision: other"


def failure_table(trials: list[dict]) -> str:
    """Failures by cause per method and world kind (in order of appearance) as GitHub Markdown."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for t in trials:
        groups.setdefault((t["method"], t["world"]), []).append(t)
    lines = ["| method | world | trials | " + " | ".join(FAILURE_CAUSES) + " |",
             "| --- | --- | --- | " + " | ".join("---" for _ in FAILURE_CAUSES) + " |"]
    for (method, world), group in groups.items():
        causes = [failure_cause(t) for t in group]
        lines.append(f"| {method} | {world} | {len(group)} | " + " | ".join(str(causes.count(c)) for c in FAILURE_CAUSES)
                     + " |")
    return "\n".join(lines)


def write_results(rows: list[dict], trials: list[dict], out: Path, meta: dict,
                  planning_paired: list[dict] | None = None) -> dict[str, Path]:
    """results.md (the table, failures by cause, then the paired table of :func:`paired.paired_rows` when there are two methods or
    more, then the paired planning times when given), results.csv (rows), results.json (``rows``, ``paired``,
    ``planning_time_paired`` and ``meta``: command, machine, timings) and trials.json. A ValueError (methods'
    seeds differ) comes after trials.json is written."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / name for name in ("results.md", "results.csv", "results.json", "trials.json")}
    paths["trials.json"].write_text(json.dumps(trials, indent=1))
    pairs = paired.paired_rows(trials)
    text = markdown_table(rows) + "\n\n" + LEGEND + "\n\nFailures by cause (a collision's obstacle: the first one " \
        "the robot's hull touched):\n\n" + failure_table(trials) + "\n"
    if pairs:
        text += "\n" + paired.paired_markdown_table(pairs) + "\n\n" + PAIRED_LEGEND + "\n"
    if planning_paired:
        text += "\n" + planning_time_table(planning_paired) + "\n\n" + PLANNING_LEGEND + "\n"
    paths["results.md"].write_text(text + "\n" + provenance_line(meta) + "\n")
    with paths["results.csv"].open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    tables = {key: [{k: _clean(v) for k, v in r.items()} for r in table] for key, table in (("rows", rows),
                                                                                               ("paired", pairs))}
    paths["results.json"].write_text(json.dumps({"meta": meta, **tables,
                                                 "planning_time_paired": [{k: _clean(v) for k, v in r.items()}
                                                                          for r in planning_paired or []]},
                                                indent=1))
    return paths


# ----------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on the machines this runs on
    import matplotlib.pyplot as plt

    return plt


def plot_summary(rows: list[dict], path: Path) -> Path:
    """Success rate (with its 95% interval), mean energy of successful trials and planning time per method and
    world: the panels of the paper's comparison figure."""
    plt = _pyplot()
    rows = [r for r in rows if r["world"] != "all"]
    labels = [f"{r['method']}\n{r['world']}" for r in rows]
    x = np.arange(len(rows))
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(max(6, 1.3 * len(rows)), 11))
    rate = np.array([r["success_rate"] for r in rows])
    err = np.array([[r["success_rate"] - r["ci_low"], r["ci_high"] - r["success_rate"]] for r in rows]).T
    ax1.bar(x, 100 * rate, yerr=100 * err, capsize=4, color="tab:blue")
    ax1.set(ylabel="success rate (%)", ylim=(0, 105), title="success (95% Wilson interval)")
    ax2.bar(x, [r["energy_J"] for r in rows], color="tab:orange")
    ax2.set(ylabel="energy (J)", title="energy of successful trials")
    plan_ms = np.array([r["planning_ms"] for r in rows], float)
    ax3.bar(x, np.nan_to_num(plan_ms), color="tab:green")
    ax3.set(ylabel="planning time (ms)", title="planning time per plan")
    if (plan_ms > 0).any():
        ax3.set_yscale("log")  # the ESDF planner's plans take tens of times AGR-Planner's
    for ax in (ax1, ax2, ax3):
        ax.set_xticks(x, labels, fontsize=8, rotation=15, ha="right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_moving_time(trials: list[dict], path: Path) -> Path:
    """Distribution of the moving time of successful trials per method (box plot over world kinds)."""
    plt = _pyplot()
    methods = list(dict.fromkeys(t["method"] for t in trials))
    data = [[t["moving_time"] for t in trials if t["method"] == m and t["success"]] for m in methods]
    fig, ax = plt.subplots(figsize=(max(5, 1.5 * len(methods)), 4))
    ax.boxplot([d if d else [np.nan] for d in data], showmeans=True)
    ax.set_xticks(np.arange(1, len(methods) + 1), methods, fontsize=8)
    ax.set(ylabel="moving time (s)", title="moving time of successful trials")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def draw_layout(ax, cfg: worlds.WorldConfig, layout: dict) -> None:
    """Top view of a world's obstacles (``layout``: numpy fields of one :class:`worlds.Layout`): walls as
    rectangles, rings as their horizontal chord, movers as circles at t = 0 with their velocity."""
    from matplotlib.patches import Circle, Polygon

    wx, wy, _ = cfg.wall_half
    corners = np.array([[-wx, -wy], [wx, -wy], [wx, wy], [-wx, wy]])
    for (x, y), yaw in zip(layout["wall_xy"], layout["wall_yaw"]):
        c, s = np.cos(yaw), np.sin(yaw)
        ax.add_patch(Polygon(corners @ np.array([[c, s], [-s, c]]) + [x, y], color="0.45"))
    for pos, yaw in zip(layout["ring_pos"], layout["ring_yaw"]):
        d = cfg.ring_radius * np.array([-np.sin(yaw), np.cos(yaw)])
        ax.plot(*np.stack([pos[:2] - d, pos[:2] + d]).T, color="goldenrod", lw=2)
    for xy, v in zip(layout["mover_xy0"], layout["mover_vel"]):
        ax.add_patch(Circle(xy, cfg.mover_radius, color="tab:blue", alpha=0.5))
        ax.arrow(*xy, *v, width=0.02, color="tab:blue")
    hx, hy = cfg.half_extent
    ax.set(xlim=(-hx, hx), ylim=(-hy, hy), aspect="equal")


def draw_trajectory(ax, pos: np.ndarray, airborne: np.ndarray, start, goal) -> None:
    """A robot path (T, 3) with ground segments green and flight segments red; start and goal marked."""
    from matplotlib.collections import LineCollection

    segments = np.stack([pos[:-1, :2], pos[1:, :2]], 1)
    colours = np.where(airborne[1:, None], [video.FLIGHT_RGBA], [video.GROUND_RGBA])
    ax.add_collection(LineCollection(segments, colors=colours, linewidths=2))
    ax.plot(*start[:2], "ko", ms=5)
    ax.plot(*goal[:2], "k*", ms=10)


def plot_trajectories(panels: list[dict], path: Path, columns: int = 4) -> Path:
    """Top views, one panel per dict with keys title, world (WorldConfig), layout (numpy dict), pos (T, 3),
    airborne (T,), start, goal."""
    plt = _pyplot()
    n = max(len(panels), 1)
    cols = min(columns, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows), squeeze=False)
    for ax, p in zip(axes.ravel(), panels):
        draw_layout(ax, p["world"], p["layout"])
        draw_trajectory(ax, p["pos"], p["airborne"], p["start"], p["goal"])
        ax.set_title(p["title"], fontsize=8)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    fig.suptitle("trajectories: ground (green), flight (red)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_local_map(logodds: np.ndarray, observed: np.ndarray, origin: np.ndarray, resolution: float, path: Path,
                   robot=None, title: str = "local map") -> Path:
    """Bird's-eye view of a local map (X, Y, Z): observed occupied (black), predicted-only occupied, i.e. the
    network's completion of unobserved voxels (orange), observed free (light grey), unknown (white)."""
    plt = _pyplot()
    occ = logodds > 0
    seen_occ = np.any(occ & observed, axis=2)
    predicted = np.any(occ & ~observed, axis=2) & ~seen_occ
    free = np.any(observed, axis=2) & ~seen_occ & ~predicted
    image = np.ones((*occ.shape[:2], 3))
    image[free] = 0.85
    image[predicted] = (1.0, 0.55, 0.0)
    image[seen_occ] = 0.0
    nx, ny = occ.shape[:2]
    extent = (origin[0], origin[0] + nx * resolution, origin[1], origin[1] + ny * resolution)
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.imshow(np.transpose(image, (1, 0, 2)), origin="lower", extent=extent)
    if robot is not None:
        ax.plot(*np.asarray(robot)[:2], "b^", ms=8)
    ax.set(title=f"{title}: observed (black), predicted (orange), free (grey)", xlabel="x (m)", ylabel="y (m)")
    ax.title.set_fontsize(8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
