"""Where a compiled JAX function's device time goes: its kernels, timed by the JAX profiler, named by their
HLO instruction and the Python line that made it.

    from omega_jax.devtools import kernel_profile

    compiled = jax.jit(f).lower(*args).compile()
    rows = kernel_profile.profile(lambda: compiled(*args), compiled.as_text(), calls=5)
    print("\\n".join(kernel_profile.table(rows, top=25)))

A GPU trace holds one event per kernel launch on the device's streams; a CPU trace one event per XLA thunk on
the runtime's threads. Both carry the HLO instruction (``hlo_op``); the compiled HLO text maps an instruction to
its ``op_name`` and, through the module's stack-frame tables, to the innermost Python line outside installed
libraries. Times are summed per instruction and divided by the number of calls traced, so a row is
milliseconds per call. On a GPU a row also holds the stream's idle time just before its kernels (the step's
time that no kernel fills: launches, host work); parallel CPU threads add up, so on a CPU the rows can exceed
the wall time. On a GPU the JAX profiler needs CUPTI (part of the CUDA plugin's wheels).
"""

from __future__ import annotations

import collections
import dataclasses
import re
import tempfile
import warnings
from pathlib import Path

import jax

__all__ = ["KernelRow", "aggregate", "by_source", "hlo_sources", "line_times", "lines_table", "profile", "table"]

_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{([^}]*)\}")
_FIELD = re.compile(r'(\w+)=("(?:[^"\\]|\\.)*"|\S+)')
_TABLES = ("FileNames", "FunctionNames", "FileLocations", "StackFrames")
_LIBRARIES = ("site-packages", "dist-packages")


@dataclasses.dataclass(frozen=True)
class KernelRow:
    """One HLO instruction's kernels: ms per traced call, the stream's idle ms just before them (``line_times``),
    launches per call, kernel name(s), JAX's op_name and the Python file:line that made it ("" where the HLO
    has no such metadata)."""

    hlo_op: str
    ms_per_call: float
    idle_ms_per_call: float
    launches_per_call: float
    kernels: str
    op_name: str
    where: str


def _stack_tables(lines: list[str]) -> dict[str, dict[int, str]]:
    """The HLO text's stack-frame tables (FileNames, FunctionNames, FileLocations, StackFrames): id -> entry."""
    tables, current = {}, None
    for line in lines:
        if line.strip() in _TABLES:
            current = tables.setdefault(line.strip(), {})
        elif current is not None and line.strip():
            key, _, value = line.strip().partition(" ")
            if key.isdigit():
                current[int(key)] = value
            else:
                current = None
        else:
            current = None
    return tables


def _frame_location(tables: dict[str, dict[int, str]], frame: int) -> str:
    """"file:line (function)" of the innermost frame of stack ``frame`` outside installed libraries (jax, flax,
    ...: files under site-packages or dist-packages), else of the innermost frame; "" when unknown."""
    frames = tables.get("StackFrames", {})
    chain, seen = [], set()
    while frame in frames and frame not in seen:
        seen.add(frame)
        fields = dict(_FIELD.findall(frames[frame].strip("{}")))
        location = tables.get("FileLocations", {}).get(int(fields.get("file_location_id", -1)), "")
        location = dict(_FIELD.findall(location.strip("{}")))
        file = tables.get("FileNames", {}).get(int(location.get("file_name_id", -1)), "").strip('"')
        function = tables.get("FunctionNames", {}).get(int(location.get("function_name_id", -1)), "").strip('"')
        chain.append((file, location.get("line", "?"), function))
        # the tables write a frame's parent as its id + 1 (0: none), as a module's outermost frame shows
        frame = int(fields.get("parent_frame_id", 0)) - 1
    ours = [c for c in chain if c[0] and not any(lib in c[0] for lib in _LIBRARIES)]
    file, line, function = (ours or chain or [("", "", "")])[0]
    return f"{Path(file).name}:{line} ({function})" if file else ""


def hlo_sources(hlo_text: str) -> dict[str, tuple[str, str]]:
    """Instruction name -> (op_name, "file:line (function)") from a compiled HLO module's text (instructions
    without metadata are left out). The op_name is JAX's name stack and primitive, e.g.
    ``jit(step)/semantic/gather``; the line is the innermost caller outside installed libraries, read from the
    module's stack-frame tables (or a ``source_file``/``source_line`` pair where XLA writes those instead)."""
    lines = hlo_text.splitlines()
    tables, out = _stack_tables(lines), {}
    for line in lines:
        match = _INSTRUCTION.match(line)
        if not match:
            continue
        fields = {k: v.strip('"') for k, v in _FIELD.findall(match.group(2))}
        if "source_file" in fields:
            where = f"{Path(fields['source_file']).name}:{fields.get('source_line', '?')}"
        else:
            where = _frame_location(tables, int(fields.get("stack_frame_id", -1)))
        out[match.group(1)] = (fields.get("op_name", ""), where)
    return out


def line_times(events: list[tuple[int, int, str, str]], on_device: bool) -> list[tuple[str, str, int, int]]:
    """(hlo_op, kernel name, self ns, idle ns) of one trace line's (start ns, end ns, hlo_op, name) events.

    A CPU thread's thunk that runs others (a while loop runs its body's) counts only its time outside them. On a
    device stream, idle is the time the stream had nothing to run just before the kernel (since the end of the
    kernels before it; 0 for the line's first): launch latency, the host's work, waits for the host.
    """
    events = sorted(([s, e, op, name, e - s] for s, e, op, name in events), key=lambda e: (e[0], -e[1]))
    out, open_, busy_until = [], [], None  # open_: the thunks enclosing the current one, innermost last
    for event in events:
        start, end, op, name, _ = event
        idle = 0 if busy_until is None or not on_device else max(start - busy_until, 0)
        busy_until = end if busy_until is None else max(busy_until, end)
        if not on_device:
            while open_ and open_[-1][1] <= start:
                open_.pop()
            if open_ and end <= open_[-1][1]:
                open_[-1][4] -= end - start
            open_.append(event)
        out.append(idle)
    return [(op, name, ns, idle) for (_, _, op, name, ns), idle in zip(events, out)]


def _events(profile: jax.profiler.ProfileData):
    """``line_times`` of each device stream (GPU) or runtime thread (CPU) of a trace, all lines together."""
    for plane in profile.planes:
        on_device = plane.name.startswith("/device:")
        if not (on_device or plane.name == "/host:CPU"):
            continue
        for line in plane.lines:
            if on_device and not line.name.startswith("Stream"):
                continue  # derived lines (XLA Ops, XLA Modules, ...) would count the same time again
            events = []
            for event in line.events:
                stats = dict(event.stats)
                if "hlo_op" in stats and not event.name.startswith("end:"):
                    events.append((event.start_ns, event.end_ns, str(stats["hlo_op"]), event.name))
            yield from line_times(events, on_device)


def profile(call, hlo_text: str, calls: int = 5) -> list[KernelRow]:
    """Trace ``calls`` calls of ``call()`` (which must block until its results are ready; warm it up first)
    and return one row per HLO instruction, the most time first. Raises when the trace holds no kernel."""
    if calls < 1:
        raise ValueError(f"calls must be >= 1, got {calls}")
    with tempfile.TemporaryDirectory() as directory:
        with jax.profiler.trace(directory):
            for _ in range(calls):
                call()
        files = sorted(Path(directory).rglob("*.xplane.pb"))
        if not files:
            raise RuntimeError(f"the profiler wrote no .xplane.pb under {directory}")
        data = jax.profiler.ProfileData.from_file(str(files[-1]))
    with warnings.catch_warnings():  # jaxlib's event stats type warns of a missing __module__ when read
        warnings.simplefilter("ignore", DeprecationWarning)
        events = list(_events(data))
    if not events:
        found = [(p.name, [line.name for line in p.lines][:6]) for p in data.planes]
        raise RuntimeError(f"no kernel events with an hlo_op in the trace; planes and lines: {found}")
    return aggregate(events, hlo_sources(hlo_text), calls)


def _plain(name: str) -> str:
    return re.sub(r"[.\-]", "_", name)


def aggregate(events, sources: dict[str, tuple[str, str]], calls: int) -> list[KernelRow]:
    """Rows from (hlo_op, kernel name, ns, idle ns) events of ``calls`` calls, the most time first. XLA on a GPU runs
    runs of kernels as one command buffer (a CUDA graph), whose events all carry the buffer's name as hlo_op;
    such a kernel is counted under the instruction its name comes from (``gemm_fusion_dot_155`` from
    ``gemm_fusion_dot.155``), where one matches, else under the buffer."""
    by_plain = {_plain(op): op for op in sources}
    time_ns, idle_ns, launches = collections.Counter(), collections.Counter(), collections.Counter()
    names = collections.defaultdict(set)
    for op, name, ns, idle in events:
        if op.startswith("command_buffer"):
            op = by_plain.get(_plain(name), op)
        time_ns[op] += ns
        idle_ns[op] += idle
        launches[op] += 1
        names[op].add(name)
    return [
        KernelRow(op, ns / calls / 1e6, idle_ns[op] / calls / 1e6, launches[op] / calls,
                  ", ".join(sorted(names[op]))[:80], *sources.get(op, ("", "")))
        for op, ns in time_ns.most_common()
    ]  # fmt: skip


def by_source(rows: list[KernelRow]) -> list[tuple[str, float]]:
    """(file:line, ms per call) summed over the instructions each Python line made, the most time first;
    instructions without metadata count under "?"."""
    total = collections.Counter()
    for r in rows:
        total[r.where or "?"] += r.ms_per_call
    return total.most_common()


def lines_table(lines: list[tuple[str, float]], top: int = 25) -> list[str]:
    """Markdown lines of ``by_source``'s (file:line, ms per call) pairs, the first ``top``."""
    return ["| ms / call | line |", "|---|---|"] + [f"| {ms:.3f} | {where} |" for where, ms in lines[:top]]


def table(rows: list[KernelRow], top: int = 25) -> list[str]:
    """Markdown lines: the ``top`` rows and the rest summed, with each row's share of the kernel time."""
    total = sum(r.ms_per_call for r in rows) or 1.0
    lines = ["| ms / call | share | idle ms before | launches | HLO instruction | kernel | op_name | line |",
             "|---" * 8 + "|"]  # fmt: skip
    for r in rows[:top]:
        lines.append(f"| {r.ms_per_call:.3f} | {100 * r.ms_per_call / total:.1f} % | {r.idle_ms_per_call:.3f} | "
                     f"{r.launches_per_call:g} | {r.hlo_op} | {r.kernels} | {r.op_name[-70:]} | {r.where} |")  # fmt: skip
    rest, rest_idle = (sum(getattr(r, k) for r in rows[top:]) for k in ("ms_per_call", "idle_ms_per_call"))
    lines.append(f"| {rest:.3f} | {100 * rest / total:.1f} % | {rest_idle:.3f} | | {max(len(rows) - top, 0)} others | | | |")
    lines.append(f"| {total:.3f} | 100 % | {sum(r.idle_ms_per_call for r in rows):.3f} | | all kernels | | | |")
    return lines
