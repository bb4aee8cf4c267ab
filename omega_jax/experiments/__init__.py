"""Batch planning experiments: problem families (generated, recorded, SemanticKITTI cuts), sweeps of planners x
planner parameters with their results files and figures, and gradient tuning of the planner's cost weights
(``python -m omega_jax.experiments``; docs/experiments.md)."""

from omega_jax.experiments.cli import SweepArgs, TuneArgs, base_config, main, run_sweep_command, run_tune_command
from omega_jax.experiments.families import FAMILIES, FamilyConfig, kitti_files, kitti_problems, load_family
from omega_jax.experiments.metrics import (
    CLEARANCE_BINS,
    METRICS,
    QUANTILES,
    PlanMetrics,
    distance_field,
    plan_metrics,
    summarize,
)
from omega_jax.experiments.problems import Problems, load_problems, random_problems, save_problems
from omega_jax.experiments.results import plot_results, provenance, read_csv, read_json, write_csv, write_json
from omega_jax.experiments.sweep import (
    PLANNERS,
    config_value,
    distance_fields,
    grid,
    parse_sweep,
    planner_inputs,
    run_planner,
    run_sweep,
    with_value,
)
from omega_jax.experiments.tune import (
    TUNABLE,
    ObjectiveConfig,
    TuneConfig,
    compare,
    fixed_plans,
    load_tuned,
    loss_fn,
    objective,
    references,
    save_tuned,
    tune_weights,
    tuned_config,
)

__all__ = [
    "cli", "families", "metrics", "problems", "results", "sweep", "tune", "CLEARANCE_BINS", "FAMILIES", "METRICS",
    "PLANNERS", "QUANTILES", "TUNABLE", "FamilyConfig", "ObjectiveConfig", "PlanMetrics", "Problems", "SweepArgs",
    "TuneArgs", "TuneConfig", "base_config", "compare", "config_value", "distance_field", "distance_fields",
    "fixed_plans", "grid", "kitti_files", "kitti_problems", "load_family", "load_problems", "load_tuned", "loss_fn",
    "main", "objective", "parse_sweep", "plan_metrics", "planner_inputs", "plot_results", "provenance",
    "random_problems", "read_csv", "read_json", "references", "run_planner", "run_sweep", "run_sweep_command", "run_tune_command", "save_problems",
    "save_tuned", "summarize", "tune_weights", "tuned_config", "with_value", "write_csv", "write_json",
]
