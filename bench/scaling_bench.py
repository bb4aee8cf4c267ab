"""Scaling over devices: data-parallel training samples/s and world-parallel rollout steps/s per device count.

    python bench/scaling_bench.py                                  # every power of two up to the visible devices
    python bench/scaling_bench.py --devices 1 2 4 8 --json out.json
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python bench/scaling_bench.py --preset tiny --grid 32 32 16 \
        --points 8000 --worlds-per-device 2 --chunks 1 --repeats 2   # CPU smoke run (simulated devices)

Weak scaling: the per-device work is fixed (``--batch-per-device`` samples of the synthetic inputs of
``perception_bench.py``; ``--worlds-per-device`` closed-loop worlds of AGR-Planner without perception), so ideal
scaling keeps the step time flat. Efficiency at N devices = throughput(N) / (N x throughput(1)). Training times the
jitted train step (``train_step.make_train_step`` with the mesh); rollouts time ``ClosedLoop.chunk`` calls after a
compiling one (``sensor_steps`` physics steps per tick per world).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Literal

import jax
import numpy as np
import perception_bench
import tyro

from omega_jax.loop import closed_loop
from omega_jax.loop import config as loop_config
from omega_jax.runtime import parallel
from omega_jax.sim import simulator, worlds
from omega_jax.ssc import registry, train_step


@dataclasses.dataclass(frozen=True)
class Args:
    devices: tuple[int, ...] | None = None  # default: 1, 2, 4, ... up to the visible devices
    model: str = "occmamba"
    preset: Literal["paper", "tiny"] = "paper"
    grid: tuple[int, int, int] = (256, 256, 32)
    points: int = 100_000
    batch_per_device: int = 1
    worlds_per_device: int = 64
    world: str = "static"
    plan_batch: int = 0  # rollouts: worlds per planner call (0 = all of a device's worlds in one vmap)
    plan_pool: int = 0  # rollouts: > 0 runs the planner calls through lane pools this wide (BatchingConfig.plan_pool)
    chunks: int = 3  # timed rollout chunks (20 ticks each) after the compiling one
    repeats: int = 5
    max_seconds: float = 60.0
    phases: tuple[Literal["train", "rollout"], ...] = ("train", "rollout")
    seed: int = 0
    json: Path | None = None


def train_row(args: Args, n: int) -> dict:
    mesh = parallel.make_mesh(n)
    spec = registry.get_spec(args.model)
    config = registry.make_config(args.model, args.preset, grid_shape=args.grid)
    model, params, rest = train_step.build_model(spec, config, args.seed)
    tx = train_step.make_optimizer(train_step.OptimConfig(), steps_per_epoch=1)
    state = parallel.replicate(train_step.init_state(params, rest, tx, args.seed), mesh)
    host = jax.device_get(perception_bench.synthetic_batch(model.config, args.points, n * args.batch_per_device,
                                                           np.random.default_rng(args.seed), labels=True))
    batch = parallel.shard_leading(host, mesh)
    step = train_step.make_train_step(model, tx, mesh)

    def call():
        nonlocal state
        state, metrics = step(state, batch)
        jax.block_until_ready((state, metrics))

    seconds, count = perception_bench.median_seconds(call, args.repeats, args.max_seconds)
    return {"devices": n, "step_ms": seconds * 1e3, "samples_per_s": n * args.batch_per_device / seconds,
            "repeats": count}


def rollout_row(args: Args, n: int) -> dict:
    mesh = parallel.make_mesh(n)
    cfg = loop_config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config(args.world)), time_limit=1e6,
                                 batching=loop_config.BatchingConfig(plan_batch=args.plan_batch,
                                                                     plan_pool=args.plan_pool))
    loop = closed_loop.ClosedLoop(cfg, mesh=mesh if n > 1 else None)
    layouts = simulator.sample_layouts(loop.sim, jax.random.key(args.seed), n * args.worlds_per_device)
    ws = loop.init(layouts)
    start = time.perf_counter()
    ws, _ = jax.block_until_ready(loop.chunk(ws, 0))
    compile_s = time.perf_counter() - start
    times = []
    for c in range(1, args.chunks + 1):
        start = time.perf_counter()
        ws, _ = jax.block_until_ready(loop.chunk(ws, c * cfg.batching.chunk_ticks))
        times.append(time.perf_counter() - start)
    seconds = float(np.median(times))
    steps = n * args.worlds_per_device * cfg.batching.chunk_ticks * cfg.sensing.sensor_steps
    return {"devices": n, "chunk_s": seconds, "first_chunk_s": compile_s, "world_steps_per_s": steps / seconds,
            "worlds": n * args.worlds_per_device, "chunks": len(times)}


def with_efficiency(rows: list[dict], key: str) -> list[dict]:
    base = next((r[key] for r in rows if r["devices"] == 1), None)
    return [r | {"efficiency": r[key] / (r["devices"] * base) if base else None} for r in rows]


def main(args: Args) -> dict:
    counts = args.devices or tuple(2**i for i in range(jax.device_count().bit_length()) if 2**i <= jax.device_count())
    out = {"device": perception_bench.device_name(), "device_count": jax.device_count(), "jax": jax.__version__,
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "args": {k: str(v) for k, v in
           vars(args).items()}}  # fmt: skip
    if "train" in args.phases:
        out["train"] = with_efficiency([train_row(args, n) for n in counts], "samples_per_s")
    if "rollout" in args.phases:
        out["rollout"] = with_efficiency([rollout_row(args, n) for n in counts], "world_steps_per_s")
    print(f"{out['device']} x {out['device_count']}, jax {out['jax']}, {out['date']}")
    for phase, key in (("train", "samples_per_s"), ("rollout", "world_steps_per_s")):
        for r in out.get(phase, []):
            eff = "-" if r["efficiency"] is None else f"{100 * r['efficiency']:.0f} %"
            print(f"{phase:8s} {r['devices']:2d} devices: {r[key]:10.1f} {key}, efficiency {eff}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main(tyro.cli(Args))
