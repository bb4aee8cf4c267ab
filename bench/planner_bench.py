"""AGR-Planner benchmark: success rate, plan quality, single-plan latency, batched throughput, ESDF baseline.

CPU (modest):  python bench/planner_bench.py --chunk 0 --batch-sizes 1 8
GPU (full):    python bench/planner_bench.py --num-problems 1000 --batch-sizes 1 64 1024 4096 --pool-sizes 1024 4096
Fixed work:    python bench/planner_bench.py --back-end fixed --fixed-steps 6 --chunk 0 --batch-sizes 1 64 --no-esdf
Times are medians over ``repeats`` calls after compilation; the ESDF time includes its distance transform.
Quality (the sweep's successful plans): weighted cost, clearance (the least distance of the curve, 256 samples, to
the raw grid's obstacles, by the exact distance field), duration, energy (the search's units: int |a|^2 dt +
w_time T + w_air x air time). With a back end other than the default, the default's sweep runs too and the quality
figures of both are given over the problems both solve (paired).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from omega_jax.devtools import kernel_profile
from omega_jax.experiments.problems import random_problems
from omega_jax.geometry.bspline import evaluate_bspline
from omega_jax.planning.bspline_optimizer import FixedWork, OptimizerConfig
from omega_jax.planning.inflated_map import make_map
from omega_jax.planning.planner import PlannerConfig, plan, plan_batch
from omega_jax.planning.planner_esdf import esdf, plan_esdf, trilinear


@dataclasses.dataclass(frozen=True)
class Args:
    num_problems: int = 1000
    """fixed, seeded problem set for the success rate"""
    batch_sizes: tuple[int, ...] = (1, 64, 1024, 4096)
    """batch sizes for the throughput figures"""
    chunk: int = 64
    """batch size used to sweep the problem set; 0 sweeps with the single-plan function (faster on a CPU)"""
    repeats: int = 5
    latency_problems: int = 64
    """problems timed one by one for the single-plan latency (median and 90th percentile over them)"""
    seed: int = 0
    topo_segments: int = 0
    """flipped segments for the topological alternatives (2^S candidates; the planner default is 0)"""
    pool_sizes: tuple[int, ...] = (256,)
    """lane pools for ``plan_batch`` (pooled throughput beside the vmap's, at each batch size >= 64; none: skip)"""
    harvest_when: tuple[int, ...] = (0,)
    """``plan_batch``'s harvest_when values timed for each pool (same plans; 0: its default, a quarter of the harvest)"""
    rare_when: tuple[int, ...] = (0,)
    """``plan_batch``'s rare_when values (the optimiser's round ends wait for this many lanes) timed for each pool
    (0: its default, a sixteenth of the pool)"""
    linesearch_steps: int = OptimizerConfig().linesearch_steps
    """the zoom line search's cap of cost evaluations per L-BFGS iteration (``OptimizerConfig.linesearch_steps``)"""
    vmap: bool = True
    """time the plain vmap at each batch size (off: the pools only)"""
    retry: bool = True
    """AGR-Planner's second attempt for failed plans (``PlannerConfig.retry_other_init``)"""
    back_end: str = "lbfgs"
    """``OptimizerConfig.back_end``: "lbfgs" (the default) or "fixed" (fixed work per plan)"""
    fixed_rounds: int = FixedWork().rounds
    fixed_steps: int = FixedWork().steps
    """the fixed back end's Newton steps per rebound round (``FixedWork.steps``)"""
    fixed_refine_steps: int = FixedWork().refine_steps
    paired: bool = True
    """with a back end other than the default: sweep the default too and give both quality figures over the
    problems both solve"""
    esdf: bool = True
    kernels: int = 0
    """trace each pooled call once with the JAX profiler and print its this many costliest HLO instructions and
    Python lines (``omega_jax.devtools.kernel_profile``; 0: no trace)"""
    output: str = ""
    """optional JSON file for the figures"""


def _progress(what, value):
    """One measured figure to stderr as soon as it is known, so a run cut off by a time limit keeps what it had."""
    print(f"planner_bench: {what}: {value}", file=sys.stderr, flush=True)


def _median_times(fns: dict, *args, repeats: int) -> dict:
    """Median seconds per call of each function on the same inputs, after one warm-up call each; the calls are
    interleaved (one of each per round), so a machine's slow spell falls on every variant alike."""
    times = {name: [] for name in fns}
    for fn in fns.values():
        jax.block_until_ready(fn(*args))
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(t)) for name, t in times.items()}


def _median_time(fn, *args, repeats):
    return _median_times({"fn": fn}, *args, repeats=repeats)["fn"]


def _latency(fn, problems, n, repeats, key):
    """Median and 90th percentile (ms) over the first n problems of each one's median call time."""
    lat = 1e3 * np.array([_median_time(fn, *_batch(problems, i), repeats=repeats) for i in range(n)])
    return {f"{key}_ms": float(np.median(lat)), f"{key}_p90_ms": float(np.percentile(lat, 90))}


def _batch(problems, idx):
    return (
        jnp.asarray(problems.occupancy[idx]),
        jnp.asarray(problems.origin[idx], jnp.float32),
        jnp.asarray(problems.resolution[idx], jnp.float32),
        jnp.asarray(problems.start[idx], jnp.float32),
        jnp.asarray(problems.goal[idx], jnp.float32),
    )


def _planner(fn, cfg):
    """fn(occupancy, origin, resolution, start, goal) from rest; batched or not as ``fn`` is."""
    return lambda occ, origin, res, start, goal: fn(occ, origin, res, start, jnp.zeros_like(start), jnp.zeros_like(start), goal, cfg)


def _quality(cfg: PlannerConfig, samples: int = 256):
    """fn(occupancy, origin, resolution, plan) -> dict of () figures of one plan: status, cost, clearance (m, least
    distance of the curve to the raw grid's obstacles), duration (s), energy (int |a|^2 dt + w_time T + w_air x
    air time, the search's weights)."""
    search = cfg.search

    def fn(occ, origin, res, p):
        raw = make_map(occ, origin, res, 0.0, 0)
        field = esdf(raw)
        t = jnp.linspace(0.0, 1.0, samples) * p.duration
        pos, _, acc = evaluate_bspline(p.control_points, p.mask, p.dt, t)
        w = jnp.full(samples, 1.0).at[0].set(0.5).at[-1].set(0.5) * p.duration / (samples - 1)
        energy = jnp.sum(w * jnp.sum(acc**2, -1)) + search.w_time * p.duration + search.w_air * p.air_time
        clearance = jnp.min(trilinear(field, raw, pos))
        return {"status": p.status, "cost": p.cost, "clearance": clearance, "duration": p.duration, "energy": energy}

    return fn


def _sweep(single, batched, quality, problems, chunk) -> dict:
    """Each problem's ``quality`` figures (arrays over the problems), planned one by one (chunk 0) or in chunks."""
    def figures(plan_fn, idx):
        inputs = _batch(problems, idx)
        return jax.device_get(quality(*inputs[:3], plan_fn(*inputs)))

    if chunk == 0:
        rows = [figures(single, i) for i in range(len(problems.start))]
        return {k: np.array([r[k] for r in rows]) for k in rows[0]}
    vq, rows = jax.vmap(quality), []
    for lo in range(0, len(problems.start), chunk):
        idx = np.arange(lo, lo + chunk) % len(problems.start)
        inputs = _batch(problems, idx)
        rows.append({k: np.asarray(v)[: len(problems.start) - lo] for k, v in jax.device_get(vq(*inputs[:3], batched(*inputs))).items()})
    return {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}


def _quality_figures(sweeps: dict) -> dict:
    """Success rate and the mean of each quality figure over the problems every sweep solves, per sweep."""
    both = np.all([s["status"] == 0 for s in sweeps.values()], axis=0)
    out = {"paired_problems": int(np.sum(both))}
    for name, s in sweeps.items():
        out[name] = {"success_rate": float(np.mean(s["status"] == 0)),
                     **{k: float(np.mean(s[k][both])) for k in ("cost", "clearance", "duration", "energy")}}
    return out


def main(args: Args):
    fixed = FixedWork(rounds=args.fixed_rounds, steps=args.fixed_steps, refine_steps=args.fixed_refine_steps)
    solver = OptimizerConfig(linesearch_steps=args.linesearch_steps, back_end=args.back_end, fixed=fixed)
    cfg = PlannerConfig(topo_segments=args.topo_segments, retry_other_init=args.retry, solver=solver)
    problems = random_problems(args.seed, max(args.num_problems, max(args.batch_sizes)))
    sweep_set = problems.subset(slice(0, args.num_problems))
    out = {"device": str(jax.devices()[0]), "jax": jax.__version__, "machine": platform.processor() or platform.machine(), "config": repr(cfg)}

    ours = _planner(plan, cfg)
    single = jax.jit(ours)
    batched = jax.jit(jax.vmap(ours))
    quality = jax.jit(_quality(cfg))
    sweeps = {args.back_end: _sweep(single, batched, quality, sweep_set, args.chunk)}
    status = sweeps[args.back_end]["status"]
    out["success_rate"] = float(np.mean(status == 0))
    out["status_counts"] = np.bincount(status, minlength=6).tolist()
    _progress("success", f"{out['success_rate']:.3f} over {len(status)} problems")
    if args.paired and args.back_end != OptimizerConfig().back_end:
        default = _planner(plan, dataclasses.replace(cfg, solver=OptimizerConfig(linesearch_steps=args.linesearch_steps)))
        sweeps["default"] = _sweep(jax.jit(default), jax.jit(jax.vmap(default)), quality, sweep_set, args.chunk)
    out["quality"] = _quality_figures(sweeps)
    _progress("quality", json.dumps(out["quality"]))
    out.update(_latency(single, problems, min(args.latency_problems, args.num_problems), args.repeats, "single"))
    _progress("single plan", f"{out['single_ms']:.2f} ms median")
    out["throughput"] = {}
    for b in args.batch_sizes:
        out["throughput"][b] = {}
        if args.vmap:
            t = _median_time(batched, *_batch(problems, np.arange(b)), repeats=args.repeats)
            out["throughput"][b] = {"seconds": t, "plans_per_s": b / t}
            _progress(f"vmap at batch {b}", f"{b / t:.1f} plans/s")
        inputs = _batch(problems, np.arange(b))
        variants = {}
        for p, w, r in itertools.product(args.pool_sizes if b >= 64 else (), args.harvest_when, args.rare_when):
            options = dict(pool_size=p, harvest_when=w or None, rare_when=r or None)
            pooled = jax.jit(_planner(functools.partial(plan_batch, **options), cfg))
            name = f"pool_{p}" + (f"_when_{w}" if w else "") + (f"_rare_{r}" if r else "")
            variants[name] = pooled.lower(*inputs).compile()
        seconds = _median_times(variants, *inputs, repeats=args.repeats)
        for name, pooled in variants.items():
            t, status_p = seconds[name], np.asarray(pooled(*inputs).status)
            if args.kernels:
                rows = kernel_profile.profile(lambda: jax.block_until_ready(pooled(*inputs)), pooled.as_text(), calls=1)
                lines = kernel_profile.lines_table(kernel_profile.by_source(rows), args.kernels)
                print("\n".join([f"# {name} at batch {b}: kernels", *kernel_profile.table(rows, args.kernels), "",
                                 *lines]), file=sys.stderr, flush=True)  # fmt: skip
                out[f"kernels_{name}_{b}"] = [dataclasses.asdict(r) for r in rows[: args.kernels]]
            out["throughput"][b][name] = {"seconds": t, "plans_per_s": b / t, "success_rate": float(np.mean(status_p == 0))}
            _progress(f"{name} at batch {b}", f"{b / t:.1f} plans/s, success {np.mean(status_p == 0):.3f}")
    if args.esdf:
        base = _planner(plan_esdf, cfg)
        single_esdf = jax.jit(base)
        status_esdf = _sweep(single_esdf, jax.jit(jax.vmap(base)), sweep_set, args.chunk)
        out["esdf_success_rate"] = float(np.mean(status_esdf == 0))
        out.update(_latency(single_esdf, problems, min(args.latency_problems, args.num_problems), args.repeats, "esdf_single"))
        edt = jax.jit(lambda occ: esdf(make_map(occ, jnp.zeros(3), 0.1, cfg.robot_radius, cfg.max_inflation_voxels)))
        out["esdf_transform_ms"] = 1e3 * _median_time(edt, jnp.asarray(problems.occupancy[0]), repeats=args.repeats)
        out["time_reduction_vs_esdf"] = 1.0 - out["single_ms"] / out["esdf_single_ms"]
    print(json.dumps(out, indent=2))
    if args.output:
        with open(args.output, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main(tyro.cli(Args))
