"""A sweep: every planner (``PLANNERS``: AGR-Planner, the ESDF baseline) x every point of a grid over named
``PlannerConfig`` fields, on one problem set, batched through lane pools.

A field is named by its dotted path in ``PlannerConfig`` (``planning.config_paths``: ``clearance``,
``solver.lambda_smooth``, ``astar.w_time``; ``config_value`` and ``with_value`` are re-exported here). A sweep
argument is ``PATH=V1,V2,...``; the grid is the product of every argument's values, in their order.

``run_planner`` plans a problem set in chunks of ``batch`` problems (the last chunk padded with the first problems,
whose plans are dropped): ``planner.plan_batch`` or ``planner_esdf.plan_esdf_batch`` with a pool of ``pool_size``
lanes, one compiled program per planner and configuration (its compile time reported apart); ``batch`` 0 plans
one problem per call (``plan`` / ``plan_esdf``). Its seconds are the plans' wall time after compilation. The
clearance metric's distance fields (``metrics.distance_field``) are computed once per problem set, outside the
timed plans. A batched and a single-plan sweep can differ on a few problems (a batched program rounds differently,
and the optimiser may grow that into another restart).
"""

from __future__ import annotations

import functools
import itertools
import time
import typing

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from omega_jax.experiments.metrics import PlanMetrics, distance_field, plan_metrics, summarize
from omega_jax.experiments.problems import Problems
from omega_jax.planning.config_paths import config_value, parse_value, with_value
from omega_jax.planning.planner import PlannerConfig, plan, plan_batch
from omega_jax.planning.planner_esdf import plan_esdf, plan_esdf_batch

__all__ = ["PLANNERS", "config_value", "distance_fields", "grid", "parse_sweep", "planner_inputs", "run_planner",
           "run_sweep", "with_value"]

PLANNERS = {"agr": (plan, plan_batch), "esdf": (plan_esdf, plan_esdf_batch)}


def parse_sweep(spec: str, config: PlannerConfig = PlannerConfig()) -> tuple[str, tuple]:
    """``PATH=V1,V2,...`` -> (PATH, (V1, V2, ...)) with the values parsed as the field's type; a ValueError
    naming the argument when it is malformed, the field unknown or a value bad."""
    path, eq, values = spec.partition("=")
    if not eq or not path.strip() or not values.strip():
        raise ValueError(f"--sweep {spec!r}: expected PATH=V1,V2,... (e.g. optimizer.lambda_smooth=0.5,1,2)")
    path = path.strip()
    parsed = tuple(parse_value(config, path, v.strip()) for v in values.split(","))
    if len(set(parsed)) != len(parsed):
        raise ValueError(f"--sweep {spec!r}: repeated values")
    return path, parsed


def grid(specs: typing.Sequence[str], config: PlannerConfig = PlannerConfig()) -> list[dict]:
    """Every point {path: value} of the product of the sweep arguments ``specs`` (one empty point when none); a
    ValueError when a path is swept twice."""
    parsed = [parse_sweep(s, config) for s in specs]
    paths = [p for p, _ in parsed]
    if len(set(paths)) != len(paths):
        raise ValueError(f"--sweep: a field is swept twice ({', '.join(paths)})")
    return [dict(zip(paths, values)) for values in itertools.product(*(v for _, v in parsed))]


def planner_inputs(problems: Problems) -> tuple:
    """``planner.plan``'s batched inputs of ``problems`` as jax arrays (float32): occupancy, origin, resolution,
    start, start_vel, start_acc, goal, movers (or None), goal_vel."""
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return (jnp.asarray(problems.occupancy), f32(problems.origin), f32(problems.resolution), f32(problems.start),
            f32(problems.start_vel), f32(problems.start_acc), f32(problems.goal),
            None if problems.movers is None else f32(problems.movers), f32(problems.goal_vel))


@functools.lru_cache(maxsize=16)
def _program(planner: str, config: PlannerConfig, batched: bool, pool_size: int, w_air: float):
    """jit of the planner and the plans' metrics, (field, occupancy, origin, resolution, start, start_vel, start_acc,
    goal, movers, goal_vel) -> PlanMetrics, one problem or a batch."""
    single, batch = PLANNERS[planner]

    def run(field, occ, origin, res, start, vel, acc, goal, movers, goal_vel):
        if batched:
            result = batch(occ, origin, res, start, vel, acc, goal, config, movers, goal_vel, pool_size=pool_size)
            return jax.vmap(lambda r, f, org, s: plan_metrics(r, f, org, s, w_air))(result, field, origin, res)
        result = single(occ, origin, res, start, vel, acc, goal, config, movers, goal_vel)
        return plan_metrics(result, field, origin, res, w_air)

    return jax.jit(run)


_COMPILED: dict = {}


def _compiled(program, args):
    """``program`` compiled for the shapes and dtypes of ``args`` (kept for the process: a sweep's later calls with
    the same planner, configuration and batch reuse it)."""
    leaves, tree = jax.tree.flatten(args)
    key = (program, tree, tuple((a.shape, a.dtype) for a in leaves))
    if key not in _COMPILED:
        _COMPILED[key] = program.lower(*args).compile()
    return _COMPILED[key]


def distance_fields(problems: Problems, batch: int = 64) -> np.ndarray:
    """(B, X, Y, Z) float16 m: ``metrics.distance_field`` of every problem (computed in chunks of ``batch``;
    float16 keeps 10,000 fields of 64 x 64 x 16 voxels in 1.3 GB, to 1e-3 relative). One field after another
    inside each chunk (``lax.map``): vmapped, the transform's loops ran 2.8x slower per field on a CPU."""
    fn = jax.jit(lambda *grids: jax.lax.map(lambda g: distance_field(*g), grids))
    out = []
    for lo in range(0, len(problems), batch):
        part = planner_inputs(problems.subset(slice(lo, lo + batch)))
        out.append(np.asarray(fn(*part[:3]), np.float16))
    return np.concatenate(out)


def run_planner(planner: str, problems: Problems, config: PlannerConfig, fields: np.ndarray | None = None,
                batch: int = 256, pool_size: int = 64, w_air: float = 10.0,
                progress: tqdm | None = None) -> tuple[PlanMetrics, float, float]:
    """``planner`` (a key of ``PLANNERS``) with ``config`` on every problem: (PlanMetrics (B,) as numpy, seconds of
    planning after compilation, seconds of compilation); ``fields`` the problems' ``distance_fields`` (None:
    computed here); ``progress`` advanced by the plans done."""
    if planner not in PLANNERS:
        raise ValueError(f"--planners {planner!r}: choose from {tuple(PLANNERS)}")
    n = len(problems)
    fields = distance_fields(problems) if fields is None else fields
    chunk = batch or 1
    program = _program(planner, config, batch > 0, min(pool_size, chunk), w_air)
    out, seconds, compile_s = [], 0.0, 0.0
    for lo in range(0, n, chunk):
        idx = np.arange(lo, lo + chunk) % n
        args = (jnp.asarray(fields[idx], jnp.float32), *planner_inputs(problems.subset(idx)))
        if batch == 0:
            args = jax.tree.map(lambda a: a[0], args)
        if lo == 0:
            t = time.perf_counter()
            compiled = _compiled(program, args)
            compile_s = time.perf_counter() - t
        t = time.perf_counter()
        metrics = jax.block_until_ready(compiled(*args))
        seconds += time.perf_counter() - t
        metrics = jax.tree.map(lambda a, keep=n - lo: np.atleast_1d(np.asarray(a))[:keep], metrics)
        out.append(metrics)
        if progress is not None:
            progress.update(min(chunk, n - lo))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *out), seconds, compile_s


def run_sweep(problems: Problems, points: list[dict], planners: typing.Sequence[str], base: PlannerConfig = PlannerConfig(),
              batch: int = 256, pool_size: int = 64, w_air: float = 10.0,
              esdf_count: int | None = None) -> list[dict]:
    """One row per (planner, grid point): the point's values (its paths as keys), planner, the summary of its plans
    (``metrics.summarize``), planning_s, ms_per_plan, compile_s. ``esdf_count``: the ESDF planner plans only the
    first this many problems (None: all)."""
    sizes = {p: min(len(problems), esdf_count) if p == "esdf" and esdf_count else len(problems) for p in planners}
    fields = distance_fields(problems)
    rows = []
    with tqdm(total=sum(sizes.values()) * len(points), desc="sweep", unit="plan") as bar:
        for planner in planners:
            subset, part = problems.subset(slice(0, sizes[planner])), fields[: sizes[planner]]
            for point in points:
                config = base
                for path, value in point.items():
                    config = with_value(config, path, value)
                bar.set_postfix_str(f"{planner} {point}")
                metrics, seconds, compile_s = run_planner(planner, subset, config, part, batch, pool_size, w_air, bar)
                rows.append({**point, "planner": planner, **summarize(metrics), "planning_s": seconds,
                             "ms_per_plan": 1e3 * seconds / len(subset), "compile_s": compile_s})
    return rows
