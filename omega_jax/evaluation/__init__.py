"""Results of closed-loop runs: tables with intervals, figures and videos."""

from omega_jax.evaluation.paired import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    DEFINITIONS,
    PAIRED_COLUMNS,
    bootstrap_interval,
    bootstrap_mean_interval,
    match_trials,
    mcnemar_exact,
    newcombe_paired_interval,
    paired_markdown_table,
    paired_row,
    paired_rows,
    paired_speedup,
    succeeded,
)
from omega_jax.evaluation.protocol import (
    KIND_SEED,
    METHODS,
    PROTOCOLS,
    ProtocolConfig,
    check_args,
    loop_config,
    method_label,
    run,
    run_kind,
    save_traces,
    write_figures,
    write_videos,
)
from omega_jax.evaluation.report import (
    COLUMNS,
    LEGEND,
    PAIRED_LEGEND,
    PLAN_STATUSES,
    draw_layout,
    draw_trajectory,
    markdown_table,
    plot_local_map,
    plot_moving_time,
    plot_summary,
    plot_trajectories,
    provenance_line,
    summarize,
    trial_records,
    wilson_interval,
    write_results,
)
from omega_jax.evaluation.video import FLIGHT_RGBA, GROUND_RGBA, VideoConfig, check_renderer, trial_frames, write_gif

__all__ = [
    "paired", "protocol", "report", "video", "BOOTSTRAP_RESAMPLES", "BOOTSTRAP_SEED", "COLUMNS", "DEFINITIONS",
    "FLIGHT_RGBA", "GROUND_RGBA", "KIND_SEED", "LEGEND", "METHODS", "PAIRED_COLUMNS", "PAIRED_LEGEND", "PLAN_STATUSES",
    "PROTOCOLS", "ProtocolConfig", "VideoConfig", "bootstrap_interval", "bootstrap_mean_interval", "paired_speedup", "check_args", "check_renderer",
    "draw_layout", "draw_trajectory", "loop_config", "markdown_table", "match_trials", "mcnemar_exact",
    "method_label", "newcombe_paired_interval", "paired_markdown_table", "paired_row", "paired_rows",
    "plot_local_map", "plot_moving_time", "plot_summary", "plot_trajectories", "provenance_line", "run", "run_kind",
    "save_traces", "succeeded", "summarize", "trial_frames", "trial_records", "wilson_interval", "write_figures",
    "write_gif", "write_results", "write_videos",
]
