"""The experiments' command line, ``python -m omega_jax.experiments {sweep,tune}`` (tyro).

    python -m omega_jax.experiments sweep --out runs/sweep --family.count 1000 \
        --sweep optimizer.lambda_smooth=0.5,1,2 --planners agr esdf --esdf-count 200
    python -m omega_jax.experiments tune --out runs/tune --train.count 64 --held-out.count 256 --held-out.seed 1

sweep writes results.json (provenance and one row per planner and grid point), results.csv and the figures
(``results.plot_results``); tune writes tuned.json (``tune.save_tuned``: read it back with ``tune.load_tuned``
or pass it to a sweep's ``--planner-params``) and results.json (the training history and the paired held-out
comparison). A bad argument exits with a message naming it (status 2).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from omega_jax.experiments import results, sweep, tune
from omega_jax.experiments.families import FamilyConfig, load_family
from omega_jax.planning.planner import PlannerConfig
from omega_jax.runtime import compile_cache

__all__ = ["SweepArgs", "TuneArgs", "base_config", "main", "run_sweep_command", "run_tune_command"]


@dataclasses.dataclass(frozen=True)
class SweepArgs:
    """A sweep: planners x the grid of ``sweep`` arguments on one problem family."""

    out: Path = Path("runs/experiments/sweep")
    family: FamilyConfig = FamilyConfig()
    sweep: tuple[str, ...] = ()
    """grid axes, each PATH=V1,V2,... over PlannerConfig fields (e.g. optimizer.lambda_smooth=0.5,1,2)"""
    planners: tuple[str, ...] = ("agr",)
    """of agr, esdf"""
    esdf_count: int = 0
    """the ESDF planner plans only the first this many problems (0: all)"""
    batch: int = 256
    """problems per planner call (0: one per call)"""
    pool_size: int = 64
    """lanes of plan_batch's pools"""
    w_air: float = 10.0
    """the energy metric's flying weight"""
    set: tuple[str, ...] = ()
    """base config settings, each PATH=VALUE"""
    planner_params: str = ""
    """a tuned-parameters file (tune's tuned.json) applied to the base config before --set"""


@dataclasses.dataclass(frozen=True)
class TuneArgs:
    """Gradient tuning on a training family, the paired comparison on a held-out family."""

    out: Path = Path("runs/experiments/tune")
    train: FamilyConfig = FamilyConfig(count=64, seed=0)
    held_out: FamilyConfig = FamilyConfig(count=256, seed=1)
    tune: tune.TuneConfig = tune.TuneConfig()
    batch: int = 256
    pool_size: int = 64
    set: tuple[str, ...] = ()
    """base config settings, each PATH=VALUE"""


def base_config(settings: tuple[str, ...], planner_params: str = "") -> PlannerConfig:
    """PlannerConfig() with a tuned-parameters file and then each PATH=VALUE of ``settings`` applied."""
    config = tune.load_tuned(planner_params) if planner_params else PlannerConfig()
    for spec in settings:
        path, eq, value = spec.partition("=")
        if not eq:
            raise ValueError(f"--set {spec!r}: expected PATH=VALUE")
        config = sweep.with_value(config, path.strip(), value.strip())
    return config


def run_sweep_command(args: SweepArgs) -> list[dict]:
    """Runs a sweep and writes its files (module doc); returns the rows."""
    unknown = [p for p in args.planners if p not in sweep.PLANNERS]
    if unknown or not args.planners:
        raise ValueError(f"--planners {list(args.planners)}: choose from {tuple(sweep.PLANNERS)}")
    base = base_config(args.set, args.planner_params)
    points = sweep.grid(args.sweep, base)
    problems = load_family(args.family)
    rows = sweep.run_sweep(problems, points, args.planners, base, args.batch, args.pool_size, args.w_air,
                           args.esdf_count or None)
    meta = results.provenance({k: str(v) for k, v in vars(args).items()})
    args.out.mkdir(parents=True, exist_ok=True)
    results.write_json(args.out / "results.json", meta, rows)
    results.write_csv(args.out / "results.csv", rows)
    results.plot_results(args.out, rows, list(points[0]))
    for r in rows:
        point = " ".join(f"{p}={r[p]}" for p in points[0])
        print(f"{r['planner']} {point}: success {r['success_rate']:.3f} of {r['plans']}, energy {r['energy_mean']:.2f}, "
              f"duration {r['duration_mean']:.2f} s, clearance q05 {r['clearance_q05']:.3f} m, "
              f"{r['ms_per_plan']:.2f} ms/plan")
    return rows


def run_tune_command(args: TuneArgs) -> dict:
    """Tunes on the training family, compares on the held-out one and writes tuned.json and results.json."""
    same = lambda f: (f.kind, f.seed, f.path, f.label)
    if same(args.train) == same(args.held_out):
        raise ValueError("--train and --held-out draw from the same problems (kind, seed, path and label): the held-out "
                         "problems must differ (e.g. --held-out.seed 1)")
    base = base_config(args.set)
    train, held_out = load_family(args.train), load_family(args.held_out)
    tuned = tune.tune_weights(train, base, args.tune)
    config = tune.tuned_config(base, tuned["params"], tuned["log_factors"])
    comparison = tune.compare(held_out, base, config, args.batch, args.pool_size, args.tune.objective.w_air)
    meta = results.provenance({k: str(v) for k, v in vars(args).items()})
    args.out.mkdir(parents=True, exist_ok=True)
    tune.save_tuned(args.out / "tuned.json", tuned["values"], meta)
    results.write_json(args.out / "results.json", meta, [{"what": "held_out", **comparison},
                                                          *({"what": "train", **h} for h in tuned["history"])])
    print(f"tuned {tuned['values']}")
    print(f"held-out ({comparison['problems']}): success {comparison['success_default']:.3f} -> "
          f"{comparison['success_tuned']:.3f}; energy {100 * comparison['energy_relative']:+.1f}% "
          f"[{100 * comparison['energy_relative_lo']:+.1f}, {100 * comparison['energy_relative_hi']:+.1f}], duration "
          f"{100 * comparison['duration_relative']:+.1f}% over {comparison['both']} problems both solved")
    return {"tuned": tuned, "comparison": comparison}


def main(argv: list[str] | None = None):
    import tyro

    args = tyro.extras.subcommand_cli_from_dict({"sweep": SweepArgs, "tune": TuneArgs}, args=argv)
    compile_cache.enable()
    try:
        return run_sweep_command(args) if isinstance(args, SweepArgs) else run_tune_command(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
