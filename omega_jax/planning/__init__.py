"""AGR-Planner and the ESDF baseline: the kinodynamic search, EGO-Planner's anchor pairs, the B-spline cost, its
optimiser and line search, the planner's inflated grid, moving obstacles and lane pools for batched planning;
planner-config fields by dotted path with the tuned-parameters file, and batches of planning problems with their
``.npz`` file.
"""

from omega_jax.planning.anchor_pairs import (
    PairSet,
    add_pairs,
    clearances,
    empty_pairs,
    flip_segments,
    known_collision,
    polygon_collision_points,
    segment_labels,
)
from omega_jax.planning.bspline_optimizer import (
    OptimizerConfig,
    OptInput,
    OptResult,
    check_trajectory,
    optimize,
    optimizer_loop,
)
from omega_jax.planning.config_paths import (
    LIMITS,
    changed_values,
    config_value,
    load_tuned,
    parse_value,
    read_tuned,
    save_tuned,
    with_value,
)
from omega_jax.planning.costs import (
    CollisionTerm,
    CostTerms,
    Problem,
    assemble,
    cost_terms,
    curvature_cost,
    dynamic_cost,
    feasibility_cost,
    feasibility_ratio,
    fitness_cost,
    ground_curvatures,
    smoothness_cost,
    terminal_cost,
    weighted_cost,
)
from omega_jax.planning.differentiable import (
    DiffPlan,
    FixedPlan,
    PlanParams,
    SolveOptions,
    curve_energy,
    energy,
    plan_differentiable,
    plan_fixed,
    plan_params,
    soft_clearance,
    solve_unrolled,
)
from omega_jax.planning.inflated_map import (
    OccupancyMap,
    floor_height,
    ground_height,
    height_above_floor,
    inflate,
    is_occupied,
    make_map,
    voxel_index,
)
from omega_jax.planning.kinodynamic_astar import (
    REACHED,
    RUNNING,
    KinoAstarConfig,
    KinoPath,
    SearchInput,
    input_set,
    obvp_cost,
    obvp_heuristic,
    search_input,
    search_loop,
)
from omega_jax.planning.lane_pool import Loop, run, run_pooled, when
from omega_jax.planning.linesearch import scale_by_zoom_linesearch, trial_stepsize
from omega_jax.planning.movers import dynamic_hits, least_gaps, mover_gaps
from omega_jax.planning.planner import (
    GOAL_IN_OBSTACLE,
    NOT_CONVERGED,
    OFF_MAP,
    OK,
    START_IN_OBSTACLE,
    PairCollision,
    PairData,
    PlannerConfig,
    PlanResult,
    assemble_ground,
    batch_maps,
    initial_from_guide,
    initial_min_jerk,
    pair_term,
    plan,
    plan_batch,
    plan_batch_with_collision,
    plan_with_collision,
)
from omega_jax.planning.planner_esdf import (
    EsdfCollision,
    edt_1d,
    esdf,
    plan_esdf,
    plan_esdf_batch,
    squared_edt,
    trilinear,
)
from omega_jax.planning.problem_sets import Problems, load_problems, save_problems

__all__ = [
    "anchor_pairs", "bspline_optimizer", "config_paths", "costs", "differentiable", "inflated_map", "kinodynamic_astar", "lane_pool", "linesearch",
    "movers", "planner", "planner_esdf", "problem_sets", "CollisionTerm", "CostTerms", "DiffPlan", "EsdfCollision", "FixedPlan", "GOAL_IN_OBSTACLE",
    "KinoAstarConfig", "KinoPath", "LIMITS", "Loop", "NOT_CONVERGED", "OFF_MAP", "OK", "OccupancyMap", "OptInput",
    "OptResult", "OptimizerConfig", "PairCollision", "PairData", "PairSet", "PlanParams", "PlanResult", "PlannerConfig",
    "Problem", "Problems", "REACHED", "RUNNING", "START_IN_OBSTACLE", "SearchInput", "SolveOptions", "add_pairs", "assemble", "assemble_ground",
    "batch_maps", "changed_values", "check_trajectory", "clearances", "config_value", "cost_terms", "curve_energy", "curvature_cost", "dynamic_cost", "dynamic_hits",
    "edt_1d", "empty_pairs", "energy", "esdf", "feasibility_cost", "feasibility_ratio", "fitness_cost", "flip_segments",
    "floor_height", "ground_curvatures", "ground_height", "height_above_floor", "inflate", "initial_from_guide",
    "initial_min_jerk", "input_set", "is_occupied", "known_collision", "least_gaps", "load_problems", "load_tuned", "make_map", "mover_gaps",
    "obvp_cost", "obvp_heuristic", "optimize", "optimizer_loop", "pair_term", "parse_value", "read_tuned", "plan", "plan_batch", "plan_differentiable", "plan_fixed", "plan_params",
    "plan_batch_with_collision", "plan_esdf", "plan_esdf_batch", "plan_with_collision", "polygon_collision_points",
    "run", "run_pooled", "save_problems", "save_tuned", "scale_by_zoom_linesearch", "search_input", "search_loop", "segment_labels",
    "smoothness_cost", "soft_clearance", "solve_unrolled", "squared_edt", "terminal_cost", "trial_stepsize", "trilinear", "voxel_index",
    "weighted_cost", "when", "with_value",
]
