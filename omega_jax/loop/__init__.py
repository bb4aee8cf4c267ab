"""The closed loop that joins perception, mapping, planning and simulation: its configuration (``config``), per-world
state (``state``), mover tracking (``tracking``), replanning policy (``policy``) and step (``replan``), the jitted loop
(``closed_loop``), the completion network's adapter (``perception``), and the simulated worlds written as
SemanticKITTI data (``sim_dataset``).
"""

from omega_jax.loop.closed_loop import ClosedLoop, airborne_height, schedule_period, trial_metrics
from omega_jax.loop.config import (
    BATCH_PLANNERS,
    CAMERA,
    COMPLETIONS,
    ORACLE_COMPLETIONS,
    LIDAR,
    MAP,
    MOVER_SOURCES,
    PLANNER,
    PLANNERS,
    ROBOT_SENSES,
    BatchingConfig,
    FusionConfig,
    LatencyConfig,
    LoopConfig,
    MoverConfig,
    SafetyConfig,
    SensingConfig,
    TargetConfig,
    UNKNOWN_RULES,
    UnknownConfig,
)
from omega_jax.loop.perception import (
    GRID,
    GROUND_CLASSES,
    MOVER_CLASSES,
    MAP_ORACLE_GRID,
    ORACLE_GRID,
    PRETRAINED,
    PRETRAINED_CAMERA,
    GridConfig,
    Perception,
    checkpoint_perception,
    load_perception,
    network_inputs,
    obstacle_classes,
    oracle_obstacles,
    predict_obstacles,
    random_perception,
    to_local_map,
)
from omega_jax.loop.policy import (
    escape_start,
    evade_point,
    hold_point,
    hold_spline,
    inflated_grid,
    local_target,
    planner_grid,
    planner_inputs,
    spline_clear,
    spline_from_guide,
    spline_from_plan,
    target_velocity,
    trajectory_unsafe,
)
from omega_jax.loop.replan import Motion, plan_start, planning_latency, replan_pooled, replan_world, replan_worlds
from omega_jax.loop.sim_dataset import FRAME_STRIDE, POINT_IDS, VOXEL, VOXEL_IDS, ExportArgs, export, main
from omega_jax.loop.state import (
    COLLISION,
    NUMERICAL,
    OUTCOMES,
    RUNNING,
    STATUS_COUNT,
    SUCCESS,
    TIMEOUT,
    Pending,
    PendingPrediction,
    PlanProblem,
    Stats,
    Trace,
    WorldState,
    init_world,
    layout_key,
)
from omega_jax.loop.tracking import (
    Movers,
    Tracks,
    mover_sweep,
    no_tracks,
    planner_movers,
    seen_movers,
    tracked_movers,
    update_tracks,
)

__all__ = [
    "closed_loop", "config", "perception", "policy", "replan", "sim_dataset", "state", "tracking", "BATCH_PLANNERS",
    "BatchingConfig", "CAMERA", "COLLISION", "COMPLETIONS", "ClosedLoop", "ExportArgs", "FRAME_STRIDE",
    "FusionConfig", "GRID", "GROUND_CLASSES", "GridConfig", "LIDAR", "LatencyConfig", "LoopConfig", "MAP",
    "MOVER_CLASSES", "MOVER_SOURCES", "UNKNOWN_RULES", "UnknownConfig", "schedule_period", "Motion", "MoverConfig", "Movers", "NUMERICAL", "ORACLE_COMPLETIONS", "ORACLE_GRID", "MAP_ORACLE_GRID", "layout_key", "OUTCOMES",
    "PLANNER", "PLANNERS", "ROBOT_SENSES", "POINT_IDS", "PRETRAINED", "PRETRAINED_CAMERA", "Pending", "PendingPrediction", "Perception", "PlanProblem", "RUNNING",
    "STATUS_COUNT", "SUCCESS", "SafetyConfig", "SensingConfig", "Stats", "TIMEOUT", "TargetConfig", "Trace",
    "Tracks", "VOXEL", "VOXEL_IDS", "WorldState", "airborne_height", "checkpoint_perception", "escape_start",
    "evade_point", "export", "hold_point", "hold_spline", "inflated_grid", "init_world", "load_perception",
    "local_target", "main", "mover_sweep", "network_inputs", "no_tracks", "obstacle_classes", "oracle_obstacles",
    "plan_start", "planner_grid", "planner_inputs", "planner_movers", "planning_latency", "predict_obstacles",
    "random_perception", "replan_pooled", "replan_world", "replan_worlds", "seen_movers", "spline_clear",
    "spline_from_guide", "spline_from_plan", "target_velocity", "to_local_map", "tracked_movers",
    "trajectory_unsafe", "trial_metrics", "update_tracks",
]
