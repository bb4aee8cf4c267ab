"""Perception benchmark: the completion networks' inference FPS, train step, peak memory and compile times.

    python bench/perception_bench.py --preset paper                  # GPU: full 256 x 256 x 32 grid, batch 6
    python bench/perception_bench.py --preset tiny --grid 64 64 32 --points 20000 --batch 2 --repeats 2   # CPU
    python bench/perception_bench.py --models occmamba sconet --phases infer --json out.json

For each network of ``omega_jax.ssc.registry.MODELS`` on synthetic random inputs of the data pipeline's shapes
(points float32 (B, P, 4) inside the grid with an all-true mask, the points' own occupancy uint8, random labels):

- infer: ``train_step.make_eval_step`` (eval mode, class ids) at batch 1, in float32 and, where the network's
  config has ``compute_dtype``, bfloat16; FPS = 1 / median step time.
- train: ``train_step.make_train_step`` (AdamW, the network's loss, state donated) at ``--batch``; step time and
  samples/s.
- stages (OccMamba only): where the inference time goes. Each part of the eval-mode forward at batch 1 (voxel
  lists, point VFE, semantic branch, geometry branch, BEV U-Net with the head, arg-max) jitted alone on the
  previous parts' outputs, next to the whole eval step; XLA fuses across parts in the whole step, so the parts
  need not add up to it.
- kernels: the whole eval step at batch 1 traced by the JAX profiler (``kernel_profile``): the device time of
  each HLO instruction with the Python line that made it, and the time per line (``--top`` rows of each).
- train_kernels: the same for the train step at ``--batch`` (the train dtypes, ``--remat`` as the train phase).

Each (network, phase, dtype) runs in a fresh spawned process, so ``peak_bytes_in_use`` of
``jax.devices()[0].memory_stats()`` is that measurement's own peak (None on CPU, which keeps no statistics) and
no buffer or allocator pool of one measurement is left for the next; the parent never starts a JAX backend
(on a GPU it would hold the memory the children need). Also reported: lower + compile time of each function
and XLA's temporary buffer size (``memory_analysis``, known on CPU as well). Times are medians over up to
``--repeats`` calls after one warm-up call, with block_until_ready.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import multiprocessing
import statistics
import sys
import time
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from flax import nnx

from omega_jax.devtools import kernel_profile
from omega_jax.runtime import machine
from omega_jax.ssc import data, occmamba, registry, sparse, train_step

Phase = Literal["infer", "train", "stages", "kernels", "train_kernels"]
DType = Literal["float32", "bfloat16"]


@dataclasses.dataclass(frozen=True)
class Args:
    models: tuple[str, ...] = tuple(registry.MODELS)
    """networks of omega_jax.ssc.registry.MODELS"""
    preset: Literal["paper", "tiny"] = "paper"
    grid: tuple[int, int, int] = (256, 256, 32)
    """voxels (X, Y, Z); the networks' grid_shape (origin and voxel size stay the preset's)"""
    points: int = data.DataConfig().max_points
    """points per sample (the pipeline's max_points)"""
    batch: int = 6
    """train-step batch (inference always runs at batch 1)"""
    repeats: int = 20
    max_seconds: float = 60.0
    """per measurement: skip the remaining repeats once its calls (warm-up included) took this long"""
    phases: tuple[Phase, ...] = ("infer", "train")
    infer_dtypes: tuple[DType, ...] = ("float32", "bfloat16")
    """compute dtypes of the infer and stages phases"""
    train_dtypes: tuple[DType, ...] = ("float32",)
    """compute dtypes of the train step (bfloat16 = TrainConfig.mixed_precision)"""
    remat: bool = False
    """recompute the stages' activations in the backward pass (OccMambaConfig.remat; networks without
    the option are skipped)"""
    top: int = 25
    """rows of the kernels phases' tables"""
    hlo_dir: Path | None = None
    """kernels phases: also write each profiled step's compiled HLO text here ({model}_{phase}_{dtype}.hlo.txt)"""
    seed: int = 0
    json: Path | None = None


@dataclasses.dataclass(frozen=True)
class Job:
    """One measurement, run in its own process."""

    model: str
    phase: Phase
    dtype: DType


def net_config(args: Args, name: str, dtype: DType):
    """The network config on the benchmark grid, or None when the network has no ``compute_dtype`` for ``dtype``."""
    config = registry.make_config(name, args.preset, grid_shape=args.grid)
    fields = {f.name for f in dataclasses.fields(config)}
    if (dtype != "float32" and "compute_dtype" not in fields) or (args.remat and "remat" not in fields):
        return None
    changes = ({"compute_dtype": dtype} if dtype != "float32" else {}) | ({"remat": True} if args.remat else {})
    return dataclasses.replace(config, **changes)


def synthetic_batch(config, points: int, batch: int, rng: np.random.Generator, labels: bool) -> dict[str, jax.Array]:
    """A device batch of the pipeline's keys, dtypes and shapes: uniform points (x, y, z, remission) inside the
    config's grid, their occupancy, and with ``labels`` random point labels, label and label_1_{f}."""
    grid, classes = np.asarray(config.grid_shape), config.num_classes
    xyz = np.asarray(config.origin) + rng.random((batch, points, 3)) * grid * config.voxel_size
    cells = np.minimum(((xyz - np.asarray(config.origin)) / config.voxel_size).astype(np.int64), grid - 1)
    occupancy = np.zeros((batch, *grid), np.uint8)
    occupancy[np.arange(batch)[:, None], cells[..., 0], cells[..., 1], cells[..., 2]] = 1
    out = {
        "points": np.concatenate([xyz, rng.random((batch, points, 1))], axis=-1).astype(np.float32),
        "point_mask": np.ones((batch, points), bool),
        "occupancy": occupancy,
    }
    if labels:
        out["point_labels"] = rng.integers(0, classes, (batch, points), dtype=np.uint8)
        out["label"] = rng.integers(0, classes, (batch, *grid), dtype=np.uint8)
        for f in data.DataConfig().scales:
            out[f"label_1_{f}"] = rng.integers(0, classes, (batch, *(grid // f)), dtype=np.uint8)
    return jax.device_put(out)


def median_seconds(call, repeats: int, max_seconds: float) -> tuple[float, int]:
    """(median wall time, calls timed) of ``call()`` (which blocks until its results are ready) over up to
    ``repeats`` calls after one untimed warm-up call; at least one call is timed, none after max_seconds."""
    start = time.perf_counter()
    call()
    times = []
    while len(times) < repeats and (not times or time.perf_counter() - start < max_seconds):
        t = time.perf_counter()
        call()
        times.append(time.perf_counter() - t)
    return statistics.median(times), len(times)


def compiled_with_stats(fn, *example) -> tuple[object, dict]:
    """``fn.lower(*example).compile()`` and its compile time (lower included) and XLA temporaries in GiB."""
    t = time.perf_counter()
    compiled = fn.lower(*example).compile()
    stats = {"compile_s": time.perf_counter() - t}
    memory = compiled.memory_analysis()
    stats["xla_temp_gib"] = memory.temp_size_in_bytes / 2**30 if memory is not None else None
    return compiled, stats


def compiled_eval_call(args: Args, model: train_step.Model, params, rest, rng) -> tuple[object, object, dict]:
    """(compiled eval step, a blocking call of it at batch 1, its compile stats); the batch has no labels, so
    no confusion matrix is computed. The weights go in as plain dicts (``train_step.plain``), as a deployment
    would pass them: they dispatch faster than ``nnx.State``."""
    batch = synthetic_batch(model.config, args.points, 1, rng, labels=False)
    params, rest = train_step.plain(params), train_step.plain(rest)
    compiled, row = compiled_with_stats(train_step.make_eval_step(model), params, rest, batch)
    return compiled, lambda: jax.block_until_ready(compiled(params, rest, batch)), row


def measure_infer(args: Args, model: train_step.Model, params, rest, rng) -> dict:
    """Eval-step time at batch 1, and the host time a call spends flattening the weights as ``nnx.State`` and
    as the plain dicts it is given (``flatten_ms``)."""
    _, call, row = compiled_eval_call(args, model, params, rest, rng)
    seconds, n = median_seconds(call, args.repeats, args.max_seconds)
    flatten = {}
    for name, trees in (("state", (params, rest)), ("plain", (train_step.plain(params), train_step.plain(rest)))):
        flatten[name] = median_seconds(lambda t=trees: jax.tree.flatten(t), 200, args.max_seconds)[0] * 1e3
    return row | {"step_ms": seconds * 1e3, "fps": 1 / seconds, "repeats": n, "flatten_ms": flatten}


def compiled_train_call(args: Args, model: train_step.Model, params, rest, rng) -> tuple[object, object, dict]:
    """(compiled train step at ``args.batch``, a blocking call of it, its compile stats); the state is donated,
    so each call takes the previous call's state."""
    tx = train_step.make_optimizer(train_step.OptimConfig(), steps_per_epoch=1)
    state = train_step.init_state(params, rest, tx, args.seed)
    batch = synthetic_batch(model.config, args.points, args.batch, rng, labels=True)
    compiled, row = compiled_with_stats(train_step.make_train_step(model, tx), state, batch)

    def call():
        nonlocal state
        state, metrics = compiled(state, batch)
        jax.block_until_ready((state, metrics))

    return compiled, call, row


def measure_train(args: Args, model: train_step.Model, params, rest, rng) -> dict:
    """Train-step time at ``args.batch``."""
    _, call, row = compiled_train_call(args, model, params, rest, rng)
    seconds, n = median_seconds(call, args.repeats, args.max_seconds)
    return row | {"step_ms": seconds * 1e3, "samples_per_s": args.batch / seconds, "repeats": n}


def measure_kernels(args: Args, model: train_step.Model, params, rest, rng, train: bool = False) -> dict:
    """The eval step at batch 1 (as ``measure_infer``), or with ``train`` the train step (as
    ``measure_train``), traced over ``args.repeats`` calls: the ``args.top`` most expensive HLO instructions
    and Python lines, in ms per call."""
    compiled, call, row = (compiled_train_call if train else compiled_eval_call)(args, model, params, rest, rng)
    seconds, _ = median_seconds(call, args.repeats, args.max_seconds)
    rows = kernel_profile.profile(call, compiled.as_text(), calls=args.repeats)
    if args.hlo_dir is not None:
        args.hlo_dir.mkdir(parents=True, exist_ok=True)
        dtype = getattr(model.config, "compute_dtype", "float32")
        phase = "train" if train else "eval"
        (args.hlo_dir / f"{model.spec.name}_{phase}_{dtype}.hlo.txt").write_text(compiled.as_text())
    return row | {
        "step_ms": seconds * 1e3,
        "kernels": [dataclasses.asdict(r) for r in rows[: args.top]],
        "kernels_total_ms": sum(r.ms_per_call for r in rows),
        "idle_total_ms": sum(r.idle_ms_per_call for r in rows),
        "idle_kernels": [dataclasses.asdict(r) for r in sorted(rows, key=lambda r: -r.idle_ms_per_call)[: args.top]],
        "lines_ms": kernel_profile.by_source(rows)[: args.top],
    }


def occmamba_stages(module: occmamba.OccMamba, batch: dict) -> list[tuple[str, object, tuple]]:
    """(name, jitted function, example inputs) of each part of OccMamba's eval forward, in order; the inputs of
    a part are the outputs of those before it, computed here once."""
    config = module.config

    def vfe(points, pv):
        features = module.preprocess(points, pv)
        return features, sparse.bev_max(features, pv.voxels[1])

    def unet(occupancy, bev_dense, sem, com):
        x = jnp.concatenate([occupancy.astype(jnp.float32), bev_dense], axis=-1)
        return occmamba.class_major_logits(module.bev(x, sem, com, None).astype(jnp.float32), config.num_classes)

    parts = {
        "voxel lists": lambda: (lambda p, m: occmamba.point_voxels(p, m, config), (batch["points"], batch["point_mask"])),
        "point VFE": lambda: (vfe, (batch["points"], out["voxel lists"])),
        "semantic branch": lambda: (lambda f, pv: module.semantic(f, pv, False)[0],
                                    (out["point VFE"][0], out["voxel lists"])),
        "geometry branch": lambda: (lambda o: module.geometry(o, False)[0], (batch["occupancy"],)),
        "BEV U-Net + head": lambda: (unet, (batch["occupancy"], out["point VFE"][1], out["semantic branch"],
                                            out["geometry branch"])),
        "arg-max": lambda: (registry.logits_to_ids, (out["BEV U-Net + head"],)),
    }  # fmt: skip
    out, stages = {}, []
    for name, make in parts.items():
        fn, example = make()
        fn = jax.jit(fn)
        out[name] = fn(*example)
        stages.append((name, fn, example))
    return stages


def measure_stages(args: Args, model: train_step.Model, params, rest, rng) -> dict:
    """Per-part times of OccMamba's inference forward at batch 1 (``occmamba_stages``) and the whole eval step,
    both on the same batch (the generator is rewound in between)."""
    state = rng.bit_generator.state
    batch = synthetic_batch(model.config, args.points, 1, rng, labels=False)
    rng.bit_generator.state = state
    row = measure_infer(args, model, params, rest, rng)
    module = nnx.merge(model.eval_graph, params, rest)
    parts = {}
    for name, fn, example in occmamba_stages(module, batch):
        call = lambda: jax.block_until_ready(fn(*example))  # noqa: E731
        parts[name] = median_seconds(call, args.repeats, args.max_seconds)[0] * 1e3
    return row | {"stages_ms": parts}




def measure(args: Args, job: Job) -> dict:
    """One measurement in this (fresh) process: the row of ``job`` with the process's peak device memory."""
    spec, config = registry.get_spec(job.model), net_config(args, job.model, job.dtype)
    model, params, rest = train_step.build_model(spec, config, args.seed)
    phase = {"infer": measure_infer, "train": measure_train, "stages": measure_stages, "kernels": measure_kernels,
             "train_kernels": functools.partial(measure_kernels, train=True)}[job.phase]  # fmt: skip
    row = phase(args, model, params, rest, np.random.default_rng(args.seed))
    stats = jax.devices()[0].memory_stats()
    peak = stats.get("peak_bytes_in_use") if stats else None
    return row | {
        "peak_gib": peak / 2**30 if peak is not None else None, "params": registry.param_count(spec, config),
        "device": machine.device_name(), "jax": jax.__version__,
    }  # fmt: skip


def run_isolated(args: Args, job: Job) -> dict:
    """``measure`` in a spawned process (a fresh JAX runtime); a failure (e.g. out of memory) becomes an error."""
    row = dataclasses.asdict(job)
    if net_config(args, job.model, job.dtype) is None:
        return row | {"note": f"skipped: {job.model} has no compute_dtype or no remat option"}
    if job.phase == "stages" and job.model != "occmamba":
        return row | {"note": "skipped: stage times are OccMamba's only"}
    context = multiprocessing.get_context("spawn")  # fork would copy this process's state, spawn starts clean
    try:
        with concurrent.futures.ProcessPoolExecutor(1, mp_context=context) as pool:
            return row | pool.submit(measure, args, job).result()
    except Exception as e:  # noqa: BLE001 - report the failure and go on with the next measurement
        return row | {"error": f"{type(e).__name__}: {(str(e).splitlines() or [''])[0][:160]}"}


def jobs(args: Args) -> list[Job]:
    dtypes = {"infer": args.infer_dtypes, "train": args.train_dtypes, "stages": args.infer_dtypes,
              "kernels": args.infer_dtypes, "train_kernels": args.train_dtypes}  # fmt: skip
    return [Job(m, p, d) for m in args.models for p in args.phases for d in dtypes[p]]


def cell(row: dict | None, key: str, spec: str) -> str:
    """A table cell: the formatted value; n/a for a value the machine does not report (peak memory on CPU);
    skip or error for a measurement not made; '-' for one not asked for."""
    if row is None:
        return "-"
    if row.get(key) is not None:
        return format(row[key], spec)
    return "skip" if "note" in row else "error" if "error" in row else "n/a"


def column_name(phase: Phase, dtype: DType) -> str:
    return f"{phase} {'fp32' if dtype == 'float32' else 'bf16'}"


def table(args: Args, rows: list[dict]) -> list[str]:
    """Markdown lines: one row per network, the phases and dtypes side by side; notes and errors below."""
    found = {(r["model"], r["phase"], r["dtype"]): r for r in rows}
    cols = [("infer", d) for d in args.infer_dtypes if "infer" in args.phases]
    cols += [("train", d) for d in args.train_dtypes if "train" in args.phases]
    notes = [r for r in rows if "note" in r or "error" in r]
    notes = [f"- {r['model']} {r['phase']} {r['dtype']}: {r.get('note') or r['error']}" for r in notes]
    if not cols:
        return notes
    head = ["model", "params"]
    head += [column_name(*c) + (" FPS" if c[0] == "infer" else " ms / samples/s") for c in cols]
    head += [f"peak GiB ({', '.join(column_name(*c) for c in cols)})", "XLA temp GiB (same order)",
             "compile s (same order)"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in args.models:
        cells = [found.get((m, *c)) for c in cols]
        params = next((f"{r['params']:,}" for r in cells if r and "params" in r), "-")
        speed = [
            cell(r, "fps", ".2f") if phase == "infer"
            else f"{cell(r, 'step_ms', '.1f')} / {cell(r, 'samples_per_s', '.2f')}"
            for r, (phase, _) in zip(cells, cols)
        ]  # fmt: skip
        per_phase = [" / ".join(cell(r, key, spec) for r in cells)
                     for key, spec in (("peak_gib", ".2f"), ("xla_temp_gib", ".3f"), ("compile_s", ".1f"))]  # fmt: skip
        lines.append("| " + " | ".join([m, params, *speed, *per_phase]) + " |")
    return lines + notes


def stages_table(rows: list[dict]) -> list[str]:
    """Markdown lines of the stages phase: one row per part, one column per dtype; none without such rows."""
    measured = [r for r in rows if "stages_ms" in r]
    if not measured:
        return []
    lines = ["", "| OccMamba part, batch 1 | " + " | ".join(f"{column_name('infer', r['dtype'])} ms" for r in measured) + " |",
             "|---|" + "---|" * len(measured)]  # fmt: skip
    for name in measured[0]["stages_ms"]:
        lines.append(f"| {name} | " + " | ".join(f"{r['stages_ms'][name]:.2f}" for r in measured) + " |")
    lines.append("| sum of the parts | " + " | ".join(f"{sum(r['stages_ms'].values()):.2f}" for r in measured) + " |")
    lines.append("| whole eval step | " + " | ".join(f"{r['step_ms']:.2f}" for r in measured) + " |")
    return lines


def kernels_tables(args: Args, rows: list[dict]) -> list[str]:
    """Markdown lines of the kernels phase: per measured (network, dtype) its top instructions and lines."""
    lines = []
    for r in (r for r in rows if "kernels" in r):
        kernels = [kernel_profile.KernelRow(**k) for k in r["kernels"]]
        step = "train step" if r["phase"] == "train_kernels" else "eval step"
        phase = "train" if r["phase"] == "train_kernels" else "infer"
        lines += ["", f"{r['model']} {step}, {column_name(phase, r['dtype'])}: kernels "
                  f"{r['kernels_total_ms']:.2f} ms per call, stream idle {r['idle_total_ms']:.2f} ms, "
                  f"step {r['step_ms']:.2f} ms"]  # fmt: skip
        lines += kernel_profile.table(kernels, args.top)[:-2]
        lines += ["", "The same, the longest idle before first:"]
        lines += kernel_profile.table([kernel_profile.KernelRow(**k) for k in r["idle_kernels"]], args.top)[:-2]
        lines += ["", *kernel_profile.lines_table(r["lines_ms"], args.top)]
    return lines


def main(args: Args) -> dict:
    rows = []
    for job in jobs(args):
        rows.append(run_isolated(args, job))
        print(f"# {job.model} {job.phase} {job.dtype}: {json.dumps(rows[-1])}", file=sys.stderr, flush=True)
    measured = next((r for r in rows if "device" in r), {})
    header = (
        f"# perception_bench: {measured.get('device', '?')}, jax {measured.get('jax', '?')}, "
        f"{time.strftime('%Y-%m-%d')}, preset {args.preset}, grid {args.grid}, {args.points} points, "
        f"train batch {args.batch}, inference batch 1{', remat' if args.remat else ''}"
    )
    print("\n".join([header, *table(args, rows), *stages_table(rows), *kernels_tables(args, rows)]))
    result = {"header": header, "args": json.loads(json.dumps(dataclasses.asdict(args), default=str)), "rows": rows}
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
