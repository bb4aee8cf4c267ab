"""What a measured result depends on: the CPU model, the vector instruction set XLA compiles for, the jax version,
the device, and the commit. Results files and benchmarks record :func:`machine_info` beside their figures.

XLA compiles CPU programs for the widest instruction set the CPU has (SSE4.2, AVX, AVX2, AVX-512), unless
``XLA_FLAGS=--xla_cpu_max_isa=...`` limits it. Programs compiled for different sets round some float32 sums and
products differently in the last bit, and the closed loop amplifies such differences into other trajectories, so
a trial's outcome can depend on this; :func:`machine_info` records both the CPU's set and the limit.
"""

from __future__ import annotations

import multiprocessing
import os
import platform
import re
import subprocess
from pathlib import Path

import jax

__all__ = ["cpu_isa", "cpu_model", "device_name", "git_commit", "machine_info", "xla_max_isa"]

# Widest first: the name XLA's --xla_cpu_max_isa takes, and the /proc/cpuinfo flag that shows the CPU has it.
_ISAS = (("AVX512", "avx512f"), ("AVX2", "avx2"), ("AVX", "avx"), ("SSE4_2", "sse4_2"))


def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what :func:`platform.processor` says."""
    found = re.search(r"^model name\s*:\s*(.+)$", _cpuinfo(), re.MULTILINE)
    return found.group(1).strip() if found else (platform.processor() or platform.machine())


def cpu_isa() -> str:
    """The widest x86 vector instruction set of this CPU, in XLA's spelling (``AVX512``, ``AVX2``, ``AVX``,
    ``SSE4_2``), or ``"unknown"`` where ``/proc/cpuinfo`` has no x86 flags (other architectures)."""
    found = re.search(r"^flags\s*:\s*(.+)$", _cpuinfo(), re.MULTILINE)
    flags = set(found.group(1).split()) if found else set()
    return next((name for name, flag in _ISAS if flag in flags), "unknown")


def xla_max_isa() -> str | None:
    """The instruction-set limit set by ``--xla_cpu_max_isa`` in ``$XLA_FLAGS`` (upper case), None when unset."""
    found = re.search(r"--xla_cpu_max_isa=(\S+)", os.environ.get("XLA_FLAGS", ""))
    return found.group(1).upper() if found else None


def device_name() -> str:
    """``"CPU: <model> (<n> cores)"`` or ``"<PLATFORM>: <device kind>"`` for the first jax device."""
    device = jax.devices()[0]
    if device.platform == "cpu":
        return f"CPU: {cpu_model()} ({multiprocessing.cpu_count()} cores)"
    return f"{device.platform.upper()}: {device.device_kind}"


def git_commit(path: str | os.PathLike | None = None) -> str | None:
    """The checked-out commit of the repository holding ``path`` (default: this package), with ``-dirty`` when
    tracked files differ from it; None outside a git checkout."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where,
                               capture_output=True, text=True, timeout=10)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def machine_info() -> dict:
    """The facts a result depends on, as a JSON-ready dict: CPU model, cores, instruction set and XLA's limit on
    it, ``XLA_FLAGS``, backend, device, jax / jaxlib / Python versions and the commit."""
    import jaxlib

    limit, native = xla_max_isa(), cpu_isa()
    order = [name for name, _ in _ISAS]
    used = native if limit not in order or native not in order else order[max(order.index(limit), order.index(native))]
    return {
        "cpu": cpu_model(), "cores": multiprocessing.cpu_count(), "cpu_isa": native, "xla_max_isa": limit,
        "isa_used": used, "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "backend": jax.default_backend(), "device": device_name(), "jax": jax.__version__,
        "jaxlib": jaxlib.__version__, "python": platform.python_version(), "commit": git_commit(),
    }
