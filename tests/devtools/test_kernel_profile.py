"""kernel_profile: HLO instructions mapped to their Python lines, and traced kernel times per call."""

import inspect

import jax
import jax.numpy as jnp
import optax
import pytest

from omega_jax.devtools import kernel_profile

STEPS = 7


def looped(x):
    y = jnp.sin(x @ x)
    return jax.lax.fori_loop(0, STEPS, lambda i, c: jnp.tanh(c @ y), x).sum()


def line_of(text: str) -> int:
    """The line number in this file of the line of ``looped`` that contains ``text``."""
    source, first = inspect.getsourcelines(looped)
    return first + next(i for i, line in enumerate(source) if text in line)


@pytest.fixture(scope="module")
def compiled():
    x = jnp.ones((128, 128))
    return jax.jit(looped).lower(x).compile(), x


def test_hlo_sources_name_this_file_and_line(compiled):
    sources = kernel_profile.hlo_sources(compiled[0].as_text())
    sines = [where for op_name, where in sources.values() if op_name.endswith("/sin")]
    assert sines and all(where.startswith(f"test_kernel_profile.py:{line_of('jnp.sin')} ") for where in sines)
    loops = [where for op_name, where in sources.values() if "while/body" in op_name and "tanh" in op_name]
    assert loops and all(f":{line_of('fori_loop')} " in where for where in loops)


def test_profile_counts_each_loop_launch_per_call_and_nests_loop_time(compiled):
    fn, x = compiled
    call = lambda: jax.block_until_ready(fn(x))  # noqa: E731
    call()
    rows = kernel_profile.profile(call, fn.as_text(), calls=2)
    body = [r for r in rows if "while/body" in r.op_name and "dot_general" in r.op_name]
    assert len(body) == 1 and body[0].launches_per_call == STEPS
    assert body[0].where.startswith(f"test_kernel_profile.py:{line_of('fori_loop')} ")
    loop = [r for r in rows if r.op_name.endswith("/while")]
    # the loop's own time excludes its body's kernels
    assert all(r.ms_per_call < body[0].ms_per_call for r in loop)
    assert [r.ms_per_call for r in rows] == sorted((r.ms_per_call for r in rows), reverse=True)
    lines = dict(kernel_profile.by_source(rows))
    assert sum(lines.values()) == pytest.approx(sum(r.ms_per_call for r in rows))
    table = kernel_profile.table(rows, top=3)
    assert len(table) == 2 + 3 + 2 and "all kernels" in table[-1]


def test_profile_refuses_no_calls(compiled):
    with pytest.raises(ValueError, match="calls"):
        kernel_profile.profile(lambda: None, compiled[0].as_text(), calls=0)


def loss_of(x):
    return optax.l2_loss(jnp.cos(x))


def test_a_line_inside_a_library_is_named_by_its_innermost_caller_outside():
    """optax's own ops come from an installed file (jax leaves such frames in); they are named by the line here
    that called optax, which a walk up the stack-frame tables reaches only through each frame's right parent."""
    text = jax.jit(lambda x: loss_of(x).sum()).lower(jnp.ones(8)).compile().as_text()
    sources = kernel_profile.hlo_sources(text)
    squares = [where for op_name, where in sources.values() if op_name.endswith(("/integer_pow", "/square"))]
    assert squares and all(where.startswith("test_kernel_profile.py:") and "(loss_of)" in where for where in squares)


def test_aggregate_counts_a_command_buffer_kernel_under_its_instruction():
    sources = {"gemm_fusion_dot.155": ("jit(f)/dot_general", "m.py:3 (f)"), "copy.2": ("", "")}
    events = [
        ("command_buffer_7", "gemm_fusion_dot_155", 3000, 10), ("command_buffer_7", "gemm_fusion_dot_155", 1000, 30),
        ("command_buffer_7", "Memset 3", 500, 0), ("copy.2", "MemcpyD2D", 200, 0),
    ]  # fmt: skip
    rows = {r.hlo_op: r for r in kernel_profile.aggregate(events, sources, calls=2)}
    assert rows["gemm_fusion_dot.155"].ms_per_call == pytest.approx(2000e-6)
    assert rows["gemm_fusion_dot.155"].idle_ms_per_call == pytest.approx(20e-6)
    assert rows["gemm_fusion_dot.155"].launches_per_call == 1 and rows["gemm_fusion_dot.155"].where == "m.py:3 (f)"
    assert rows["command_buffer_7"].ms_per_call == pytest.approx(250e-6) and rows["command_buffer_7"].kernels == "Memset 3"
    assert rows["copy.2"].launches_per_call == 0.5


def test_line_times_nest_cpu_thunks_and_find_a_streams_idle_gaps():
    # a while loop (0-100) running two body thunks; on a device stream the same intervals overlap nothing
    events = [(0, 100, "while", "w"), (10, 40, "body", "b"), (50, 90, "body", "b"), (130, 150, "next", "n")]
    cpu = kernel_profile.line_times(events, on_device=False)
    assert cpu == [("while", "w", 30, 0), ("body", "b", 30, 0), ("body", "b", 40, 0), ("next", "n", 20, 0)]
    stream = [(0, 10, "a", "a"), (25, 30, "b", "b"), (28, 40, "c", "c"), (70, 80, "d", "d")]
    assert [idle for *_, idle in kernel_profile.line_times(stream[::-1], on_device=True)] == [0, 15, 0, 30]


def test_lines_table_lists_the_first_lines():
    lines = kernel_profile.lines_table([("a.py:3 (f)", 2.0), ("b.py:9 (g)", 1.0)], top=1)
    assert lines == ["| ms / call | line |", "|---|---|", "| 2.000 | a.py:3 (f) |"]
