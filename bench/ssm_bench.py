"""Selective-scan benchmark: implementations x OccMamba layer sizes, time, compile time, memory, traffic floor.

    python bench/ssm_bench.py                 # every case that fits the machine's time budget
    python bench/ssm_bench.py --quick         # the six OccMamba layers at 1/8 length, fewer repeats
    python bench/ssm_bench.py --cases bev65k --variants full chunked4096 --json out.json

Each case runs the Mamba block's scan (D skip, SiLU(z) gate, delta bias, softplus), fp32, d_state 16.
Reported per variant: forward and forward+backward median time, compile time, XLA temporary memory
(``compiled.memory_analysis()``), and the achieved fraction of the memory-traffic floor
(design/ssm.md 5.2: read u, delta, z, B, C and write y once, at this machine's measured copy
bandwidth; the backward floor adds reading dy and writing du, ddelta, dz, dB, dC).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import tyro

from omega_jax.devtools import kernel_profile
from omega_jax.runtime import machine
from omega_jax.ssc import ssm, ssm_pallas

D_STATE = 16


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    batch: int
    length: int
    d_inner: int


CASES = (
    # The six OccMamba layers at batch 6 (design/occmamba.md 2.2), d_inner = 2 d_model.
    Case("geo1_262k_d16", 6, 262_144, 32),
    Case("geo2_32k_d32", 6, 32_768, 64),
    Case("geo3_4k_d64", 6, 4_096, 128),
    Case("sem1_16k_d64", 6, 16_384, 128),
    Case("sem2_4k_d128", 6, 4_096, 256),
    Case("sem3_1k_d256", 6, 1_024, 512),
    # The two large single-sequence cases of the issue.
    Case("bev65k", 1, 65_536, 512),
    Case("vol2m", 1, 2_097_152, 256),
)

def _portable(impl, **kw):
    return functools.partial(ssm.selective_scan, impl=impl, **kw)


VARIANTS = {
    "sequential": _portable("ref"),
    "full": _portable("full"),
    "chunked256": _portable("chunked", chunk_size=256),
    "chunked1024": _portable("chunked", chunk_size=1024),
    "chunked4096": _portable("chunked", chunk_size=4096),
    "chunked_seq1024": _portable("chunked_sequential", chunk_size=1024),
    "auto": _portable("auto"),
    "pallas": _portable("pallas"),
    # Tilings of the fused kernel (defaults: chunk 256, sub 4, block_d 64, 2 warps; the gradient kernel 32
    # channels, 1 warp; the carry across chunks "auto").
    **{
        f"pallas_{name}": functools.partial(ssm_pallas.selective_scan_pallas, **kw)
        for name, kw in {
            # The first sweep (H200, BENCHMARKS.md) ran from chunk 256, sub 8, block_d 32, 4 warps.
            "first": dict(sub=8, block_d=32, num_warps=4, grad_block_d=32, grad_num_warps=4),
            "c128": dict(chunk=128), "c512": dict(chunk=512), "s2": dict(sub=2), "s8": dict(sub=8),
            "bd32": dict(block_d=32), "bd128": dict(block_d=128), "w1": dict(num_warps=1), "w4": dict(num_warps=4),
            "bd32_w1": dict(block_d=32, num_warps=1), "bd128_w4": dict(block_d=128, num_warps=4),
            "seqcarry": dict(chunk_carry="sequential"), "assoccarry": dict(chunk_carry="associative"),
            # The backward's gradient kernel tiled on its own (default 32 channels, 1 warp; 64 / 2 before).
            "g64_w2": dict(grad_block_d=64, grad_num_warps=2), "g32_w2": dict(grad_num_warps=2),
            "g16_w1": dict(grad_block_d=16), "g16_w2": dict(grad_block_d=16, grad_num_warps=2),
            "g64_w4": dict(grad_block_d=64, grad_num_warps=4),
        }.items()
    },
}


@dataclasses.dataclass(frozen=True)
class Args:
    cases: tuple[str, ...] = tuple(c.name for c in CASES)
    variants: tuple[str, ...] = ("sequential", "full", "chunked1024", "chunked4096", "chunked_seq1024", "auto")
    repeats: int = 5
    quick: bool = False
    """Lengths / 8, two repeats: a smoke run of the six OccMamba layers."""
    max_temp_fraction: float = 0.5
    """Skip running a variant whose XLA temporaries exceed this fraction of device memory (RAM on CPU)."""
    max_seconds: float = 60.0
    """Skip the remaining repeats (and forward+backward) of a variant once one call takes longer."""
    profile: int = 0
    """Trace each variant's forward+backward with the JAX profiler and print its ``profile`` most expensive
    kernels (0: no trace; a GPU needs CUPTI)."""
    json: Path | None = None


def copy_bandwidth(n_bytes: int, repeats: int) -> float:
    """Bytes/s of a jitted x + 1 (read and write counted)."""
    x = jnp.zeros((n_bytes // 4,), jnp.float32)
    f = jax.jit(lambda x: x + 1)
    f(x).block_until_ready()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f(x).block_until_ready()
        times.append(time.perf_counter() - t)
    return 2 * n_bytes / statistics.median(times)


def floor_bytes(case: Case) -> tuple[int, int]:
    """Traffic floor of a fused scan in bytes: (forward, forward+backward), fp32, z gate fused."""
    bld, bln, s = case.batch * case.length * case.d_inner, case.batch * case.length * D_STATE, 4
    fwd = bld * 4 * s + 2 * bln * s
    bwd = bld * 8 * s + 2 * bln * s + 2 * bln * 4
    return fwd, fwd + bwd


def memory_budget() -> int:
    """Device memory in bytes (physical RAM on CPU)."""
    stats = jax.devices()[0].memory_stats() or {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"])
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def inputs(case: Case):
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    seq = (case.batch, case.length, case.d_inner)
    states = (case.batch, case.length, D_STATE)
    return (
        jax.random.normal(keys[0], seq),
        jax.random.normal(keys[1], seq) - 2.0,
        -jnp.exp(jax.random.normal(keys[2], (case.d_inner, D_STATE))),
        jax.random.normal(keys[3], states),
        jax.random.normal(keys[4], states),
        jnp.ones((case.d_inner,)),
        jax.random.normal(keys[5], seq),
        jnp.zeros((case.d_inner,)),
    )


def timed(fn, args, repeats, max_seconds):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
        if times[-1] > max_seconds:
            break
    return statistics.median(times)


def bench_variant(case: Case, variant: str, args: Args, budget: int, bandwidth: float, data):
    scan = VARIANTS[variant]

    def forward(*a):
        return scan(*a, delta_softplus=True)

    def loss(*a):
        return jnp.vdot(forward(*a), a[0])

    row = dict(case=case.name, variant=variant)
    fwd_bytes, train_bytes = floor_bytes(case)
    for label, fn in (("fwd", forward), ("fwdbwd", jax.grad(loss, argnums=tuple(range(8))))):
        t0 = time.perf_counter()
        try:
            compiled = jax.jit(fn).lower(*data).compile()
        except Exception as e:  # noqa: BLE001 - report the failure (e.g. out of memory) and go on
            row[f"{label}_error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:120]}"
            continue
        row[f"{label}_compile_s"] = time.perf_counter() - t0
        temp = compiled.memory_analysis().temp_size_in_bytes
        row[f"{label}_temp_gib"] = temp / 2**30
        if temp > args.max_temp_fraction * budget:
            row[f"{label}_error"] = "skipped: temporaries exceed the memory budget"
            continue
        first = timed(compiled, data, 1, args.max_seconds)
        if first > args.max_seconds:
            row[f"{label}_ms"] = first * 1e3
            row[f"{label}_note"] = "single run (over the time budget)"
            break
        row[f"{label}_ms"] = timed(compiled, data, args.repeats, args.max_seconds) * 1e3
        floor = fwd_bytes if label == "fwd" else train_bytes
        row[f"{label}_floor_frac"] = floor / bandwidth / (row[f"{label}_ms"] / 1e3)
        if args.profile and label == "fwdbwd":
            call = lambda: jax.block_until_ready(compiled(*data))  # noqa: E731
            kernels = kernel_profile.profile(call, compiled.as_text(), calls=args.repeats)
            row["fwdbwd_kernels"] = [dataclasses.asdict(k) for k in kernels[: args.profile]]
    return row




def fmt(row, key, spec):
    return format(row[key], spec) if key in row else "-"


def main(args: Args) -> None:
    on_cpu = jax.default_backend() == "cpu"
    bandwidth = copy_bandwidth(2**28 if on_cpu else 2**30, 5)
    budget = memory_budget()
    cases = [c for c in CASES if c.name in args.cases]
    repeats = args.repeats
    if args.quick:
        cases = [dataclasses.replace(c, length=c.length // 8) for c in cases if c.name.startswith(("geo", "sem"))]
        repeats = 2
    run_args = dataclasses.replace(args, repeats=repeats)
    header = (
        f"# ssm_bench: {machine.device_name()}, jax {jax.__version__}, {time.strftime('%Y-%m-%d')}, "
        f"copy bandwidth {bandwidth / 1e9:.1f} GB/s, fp32, d_state {D_STATE}"
    )
    print(header)
    print("| case | variant | fwd ms | fwd+bwd ms | compile s (fwd / fwd+bwd) | temp GiB (fwd / fwd+bwd) | floor fraction (fwd / fwd+bwd) |")
    print("|---|---|---|---|---|---|---|")
    rows = []
    for case in cases:
        data = inputs(case)
        for variant in args.variants:
            row = bench_variant(case, variant, run_args, budget, bandwidth, data)
            rows.append(row)
            errors = "; ".join(row[k] for k in row if k.endswith(("_error", "_note")))
            print(
                f"| {case.name} (B={case.batch}, L={case.length}, D={case.d_inner}) | {variant} "
                f"| {fmt(row, 'fwd_ms', '.2f')} | {fmt(row, 'fwdbwd_ms', '.2f')} "
                f"| {fmt(row, 'fwd_compile_s', '.1f')} / {fmt(row, 'fwdbwd_compile_s', '.1f')} "
                f"| {fmt(row, 'fwd_temp_gib', '.3f')} / {fmt(row, 'fwdbwd_temp_gib', '.3f')} "
                f"| {fmt(row, 'fwd_floor_frac', '.3f')} / {fmt(row, 'fwdbwd_floor_frac', '.3f')} |"
                + (f" {errors}" if errors else ""),
                flush=True,
            )
            if "fwdbwd_kernels" in row:
                kernels = [kernel_profile.KernelRow(**k) for k in row["fwdbwd_kernels"]]
                print("\n".join(["", *kernel_profile.table(kernels, args.profile), ""]), flush=True)
        del data
    if args.json:
        args.json.write_text(json.dumps(dict(header=header, rows=rows), indent=1))


if __name__ == "__main__":
    main(tyro.cli(Args))
