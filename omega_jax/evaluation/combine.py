"""One results folder from several protocol runs of the same layouts (made one method at a time, on other calls or
machines): the trial records pooled, the summary, failures by cause and the paired comparisons recomputed.

    python -m omega_jax.evaluation.combine --out DIR --runs RUN_DIR [RUN_DIR ...] [--labels LABEL ...]

Each RUN_DIR holds a ``rollout.py`` run's ``trials.json`` and ``results.json``. ``--labels`` renames each run's
methods (one label per run, for runs that differ only in their options, e.g. the movers' source), so that the
runs' rows stay apart: ``LABEL`` renames the one method of a run, ``METHOD=LABEL`` only that method of a run of
several (``A=X;B=Y`` two of them), ``-`` keeps a run's own labels. The runs' ``meta`` (command, machine, latency model) are kept in the
combined results.json under ``meta.runs``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import tyro

from omega_jax.evaluation import report

__all__ = ["CombineArgs", "combine", "main"]


@dataclasses.dataclass(frozen=True)
class CombineArgs:
    out: Path  # the combined results folder
    runs: tuple[Path, ...]  # rollout.py output folders (each with trials.json and results.json)
    # one per run: LABEL (a run of one method), METHOD=LABEL[;METHOD=LABEL] (methods of a run), - (keep); default:
    # the runs' own
    labels: tuple[str, ...] = ()


def _read(path: Path) -> list | dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as err:
        raise SystemExit(f"{path}: no such file (is this a rollout.py output folder?)") from err
    except json.JSONDecodeError as err:
        raise SystemExit(f"{path}: not valid JSON ({err})") from err


def combine(args: CombineArgs) -> dict:
    """Pool the runs' trials (relabelled by ``args.labels``), write results.md / .csv / .json and trials.json
    to ``args.out`` (with the runs' paired planning times) and return {"rows", "trials", "meta"}."""
    if not args.runs:
        raise SystemExit("combine: give at least one run folder")
    if args.labels and len(args.labels) != len(args.runs):
        raise SystemExit(f"--labels: {len(args.labels)} labels for {len(args.runs)} runs")
    trials, runs, planning = [], [], []
    for i, run in enumerate(args.runs):
        records = _read(run / "trials.json")
        results = _read(run / "results.json")
        methods = sorted({t["method"] for t in records})
        label = args.labels[i] if args.labels else "-"
        if "=" in label:
            renames = dict(part.split("=", 1) for part in label.split(";"))
            for old in renames:
                if old not in methods:
                    raise SystemExit(f"--labels: {run} holds no method {old!r} (it holds {methods})")
            records = [{**t, "method": renames.get(t["method"], t["method"])} for t in records]
        elif label != "-":
            if len(methods) != 1:
                raise SystemExit(f"--labels: {run} holds {len(methods)} methods ({methods}); label runs of one method "
                                 "or name the method (METHOD=LABEL)")
            records = [{**t, "method": label} for t in records]
        trials += records
        runs.append({"folder": str(run), "methods": methods, **results.get("meta", {})})
        planning += results.get("planning_time_paired", [])
    seen = {}
    for t in trials:
        key = (t["method"], t["world"], t["seed"])
        if key in seen:
            raise SystemExit(f"combine: method {t['method']!r}, world {t['world']!r}, seed {t['seed']} comes from two "
                             "runs; give --labels to tell the runs apart")
        seen[key] = True
    rows = report.summarize(trials)
    meta = {"combined_from": [str(r) for r in args.runs], "runs": runs}
    report.write_results(rows, trials, args.out, meta, planning)
    return {"rows": rows, "trials": trials, "meta": meta}


def main(argv: list[str] | None = None) -> dict:
    result = combine(tyro.cli(CombineArgs, args=argv))
    print(report.markdown_table(result["rows"]))
    return result


if __name__ == "__main__":
    main()
