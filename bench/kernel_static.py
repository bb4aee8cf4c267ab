"""The fused scan's Triton kernels compiled for a GPU on a host without one: registers, spills, loop instructions.

    pip install triton            # into any environment with this project; no GPU or driver needed
    python bench/kernel_static.py                               # bev65k-like shapes, the kernel's defaults
    python bench/kernel_static.py --block-d 32 --num-warps 1 --sub 2

Device time is scarce; this shows on the CPU what a kernel change does to what the GPU will run. For each
Pallas kernel of ``selective_scan_pallas``'s forward and backward it lowers the kernel to Triton IR as the GPU
build would (for compute capability ``--sm``), compiles it with the ``triton`` package's own compiler to PTX
and runs its bundled ``ptxas -v``, then reports the registers and spills per thread (the GPU's occupancy
follows from them) and the op mix of the kernel's main loop (one iteration: ``sub`` tokens): barriers and
shared-memory traffic (layout conversions, cross-warp reductions), shuffles, ``ex2``. Triton's version can
differ from the one inside jaxlib, so the figures are a guide, not the compiled binary: the runtime is measured
on the GPU (``ssm_bench.py --profile``).

It relies on two JAX internals of the Pallas Triton lowering (jax 0.11): the GPU query it makes before
lowering, answered here with ``--sm``, and ``lower_jaxpr_to_triton_module``, wrapped to keep each module.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import re
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import tyro

from omega_jax.ssc import ssm_pallas

LOOP_OPS = ("ex2", "bar", "shfl", "ld.shared", "st.shared", "ld.global", "st.global", "fma", "mul", "add", "mov")


@dataclasses.dataclass(frozen=True)
class Args:
    length: int = 4096
    """tokens (the loop's body does not depend on it beyond the chunk)"""
    d_inner: int = 512
    d_state: int = 16
    chunk: int = 256
    sub: int = 4
    block_d: int = 64
    num_warps: int = 2
    grad_block_d: int = 32
    grad_num_warps: int = 1
    chunk_carry: ssm_pallas.ChunkCarry = "auto"
    sm: int = 90
    """compute capability as major * 10 + minor (90: H100 / H200)"""


def triton_modules(args: Args) -> list[str]:
    """The Triton IR (text) of every Pallas kernel in the scan's forward+backward, in launch order."""
    from jax._src.pallas.triton import pallas_call_registration as registration

    class _Gpu:
        compute_capability = f"{args.sm // 10}.{args.sm % 10}"

    modules = []
    lower = registration.lowering.lower_jaxpr_to_triton_module

    def keep(*a, **k):
        result = lower(*a, **k)
        modules.append(result.module.operation.get_asm())
        return result

    seq = jnp.zeros((1, args.length, args.d_inner))
    rows = jnp.zeros((1, args.length, args.d_state))
    vec = jnp.zeros((args.d_inner,))
    data = (seq, seq, -jnp.ones((args.d_inner, args.d_state)), rows, rows, vec, seq, vec)
    tiling = dict(chunk=args.chunk, sub=args.sub, block_d=args.block_d, num_warps=args.num_warps,
                  chunk_carry=args.chunk_carry, grad_block_d=args.grad_block_d, grad_num_warps=args.grad_num_warps)

    def loss(*a):
        return jnp.vdot(ssm_pallas.selective_scan_pallas(*a, delta_softplus=True, interpret=False, **tiling), a[0])

    saved = registration.gpu_info_lib.get_gpu_info, registration.lowering.lower_jaxpr_to_triton_module
    registration.gpu_info_lib.get_gpu_info, registration.lowering.lower_jaxpr_to_triton_module = _Gpu, keep
    try:
        jax.jit(jax.grad(loss, argnums=tuple(range(8)))).trace(*data).lower(lowering_platforms=("cuda",))
    finally:
        registration.gpu_info_lib.get_gpu_info, registration.lowering.lower_jaxpr_to_triton_module = saved
    return modules


def loop_ops(ptx: str) -> collections.Counter:
    """Op counts of the PTX from the first loop block to the last branch back into the loop."""
    lines = ptx.splitlines()
    in_loop = [i for i, line in enumerate(lines) if re.match(r"^\$L__BB\d+_\d+:.*(in Loop|Loop Header)", line)]
    if not in_loop:
        return collections.Counter()
    loop_labels = {lines[i].split(":")[0] for i in in_loop}
    back = [i for i, line in enumerate(lines) if (m := re.search(r"bra(?:\.uni)?\s+(\$L__BB\d+_\d+);", line))
            and m.group(1) in loop_labels and i > in_loop[0]]  # fmt: skip
    ops = collections.Counter()
    for line in lines[in_loop[0] : max(back, default=in_loop[-1]) + 1]:
        words = line.strip().rstrip(";").split()
        if not words or words[0].startswith(("//", ".", "$", "{", "}", ")")):
            continue
        op = words[1] if words[0].startswith("@") else words[0]
        parts = op.split(".")
        ops[".".join(parts[:2]) if parts[0] in ("ld", "st") else parts[0]] += 1
    return ops


def compile_module(ttir: str, args: Args, directory: Path) -> dict:
    """Compile one module with the triton package; registers and spills from its ptxas, loop op counts."""
    os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")  # fused multiply-adds, as the GPU build compiles
    import triton
    from triton.backends.compiler import GPUTarget

    name = re.search(r"module @(\w+)", ttir).group(1)
    source = directory / f"{name}.ttir"
    source.write_text(ttir)
    warps = args.grad_num_warps if name == "_gradient_kernel" else args.num_warps
    kernel = triton.compile(str(source), target=GPUTarget("cuda", args.sm, 32),
                            options=dict(num_warps=warps, num_stages=1))  # fmt: skip
    ptx = kernel.asm["ptx"]
    (directory / f"{name}.ptx").write_text(ptx)
    arch = f"sm_{args.sm}a" if args.sm >= 90 else f"sm_{args.sm}"
    failures = []
    # The package may bundle several ptxas builds (one per PTX version); the first that takes this PTX is used.
    for ptxas in sorted(Path(triton.__file__).parent.glob("backends/nvidia/bin/ptxas*")):
        run = subprocess.run([str(ptxas), f"-arch={arch}", "-v", str(directory / f"{name}.ptx"), "-o",
                              str(directory / f"{name}.cubin")], capture_output=True, text=True)  # fmt: skip
        if run.returncode == 0:
            report = run.stderr
            break
        failures.append(f"{ptxas.name}: {run.stderr.strip()[-200:]}")
    else:
        raise RuntimeError(f"no bundled ptxas compiled {name}: {failures}")
    registers = re.search(r"Used (\d+) registers", report)
    spills = re.search(r"(\d+) bytes spill stores", report)
    return dict(kernel=name, registers=int(registers.group(1)) if registers else -1,
                spill_bytes=int(spills.group(1)) if spills else 0, loop=loop_ops(ptx))  # fmt: skip


def main(args: Args) -> None:
    print(f"# kernel_static: sm_{args.sm}, L={args.length}, D={args.d_inner}, N={args.d_state}, "
          f"chunk {args.chunk}, sub {args.sub}, block_d {args.block_d}, {args.num_warps} warps, "
          f"{args.chunk_carry} carry, gradient kernel block_d {args.grad_block_d}, {args.grad_num_warps} warps; "
          f"loop = one iteration ({args.sub} tokens)")  # fmt: skip
    print("| kernel | registers | spill bytes | loop instructions | " + " | ".join(LOOP_OPS) + " |")
    print("|---" * (4 + len(LOOP_OPS)) + "|")
    with tempfile.TemporaryDirectory() as directory:
        for ttir in triton_modules(args):
            row = compile_module(ttir, args, Path(directory))
            ops = row["loop"]
            print(f"| {row['kernel']} | {row['registers']} | {row['spill_bytes']} | {sum(ops.values())} | "
                  + " | ".join(str(ops[o]) for o in LOOP_OPS) + " |")  # fmt: skip


if __name__ == "__main__":
    main(tyro.cli(Args))
