"""AGR-Planner against the ESDF planner on the same recorded planning problems, one call each, as one robot plans.

    python bench/planning_time.py --out results/planning_time [--worlds static dynamic] [--trials 4] [--problems 64]

Records the planning problems of AGR-Planner's closed-loop runs (no perception, the protocol's layouts of each world
kind and its loop config, ``--loop.*``), draws ``--problems`` of them per kind (seeded), and times both planners on
each (``loop.replan.planning_times``: the median of 3 calls after compilation; the ESDF planner builds its
distance field inside each call). Writes results.json (per-problem times, ``evaluation.paired.paired_speedup`` per
kind and over all kinds) and results.md; the medians are what ``evaluation.protocol.REFERENCE_PLANNER_S`` holds.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import tyro

from omega_jax.evaluation import paired, protocol, report
from omega_jax.loop import LoopConfig, closed_loop
from omega_jax.runtime import compile_cache, machine


@dataclasses.dataclass(frozen=True)
class Args:
    out: Path = Path("runs/planning_time")
    worlds: tuple[str, ...] = ("static", "dynamic")
    trials: int = 4  # layouts per world kind whose AGR-Planner runs are recorded
    problems: int = 64  # problems timed per world kind
    seed: int = 0
    loop: LoopConfig = LoopConfig()


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(Args, args=argv, config=(tyro.conf.CascadeSubcommandArgs,))
    compile_cache.enable()
    proto = protocol.ProtocolConfig(trials=args.trials, seed=args.seed, loop=args.loop, paired_problems=args.problems)
    rows, every = [], {"agr": [], "esdf": []}
    for kind in args.worlds:
        cfg = protocol.loop_config(proto, kind, "agr", None)
        loop = closed_loop.ClosedLoop(cfg)
        seeds = [args.seed * 1_000_000 + protocol.KIND_SEED[kind] + i for i in range(args.trials)]
        recorder = protocol._ProblemRecorder()
        loop.run(protocol._layouts(loop.sim, seeds), on_chunk=recorder)
        row = protocol.paired_planning_time(proto, kind, recorder.problems)
        rows.append(row)
        for p in every:
            every[p] += row["times_ms"][p]
        print(f"{kind}: {len(recorder.problems)} problems recorded, {row['problems']} timed: AGR {row['median_a_ms']:.2f} ms, "
              f"ESDF {row['median_b_ms']:.2f} ms (medians), AGR faster by {100 * row['speedup']:.1f}%")
    if len(rows) > 1:
        rows.append({"world": "all", **paired.paired_speedup(every["agr"], every["esdf"]), "times_ms": every})
    meta = {"command": " ".join(sys.argv), **machine.machine_info(), "args": {k: str(v) for k, v in vars(args).items()}}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps({"meta": meta, "planning_time_paired": rows}, indent=1))
    text = report.planning_time_table(rows) + "\n\n" + report.PLANNING_LEGEND + "\n\n" + report.provenance_line(meta)
    (args.out / "results.md").write_text(text + "\n")
    print(text)
    return {"rows": rows, "meta": meta}


if __name__ == "__main__":
    main()
