"""Comparisons between separately compiled programs: a vmap against a loop, lane pools against a vmap, a world
alone against its batch, several devices against one.

Only results within one compiled program are guaranteed to repeat bit for bit. Two programs may round the last
bit of a float32 sum differently (XLA fuses and vectorises each program on its own, and differently for each
instruction set: SSE4.2, AVX2, AVX-512), and the planner's iterative parts (the search's ties between equal costs,
the optimiser's stopping test) or the closed loop can turn such a difference into another discrete result: another
status, another iteration count, a replan that fails. So a cross-program test compares

- discrete results problem by problem, allowing a stated few problems to differ (``max_differing``), and the
  continuous results of the problems that agree within stated tolerances;
- closed-loop runs only over a horizon in which a rounding difference has not yet had time to change a
  decision (:data:`LOOP_HORIZON_TICKS`), never by a counter at the end of the run.
"""

from __future__ import annotations

import numpy as np

# Ticks of a closed-loop run (0.1 s each) compared across programs: the first replan period (replans every 5
# ticks), over which both programs follow the plan made from the same start at tick 0.
LOOP_HORIZON_TICKS = 5


def differing(a, b, keys: tuple[str, ...]) -> np.ndarray:
    """(B,) bool: problems whose fields ``keys`` (attributes of two batched results) differ anywhere."""
    out = None
    for key in keys:
        x, y = np.asarray(getattr(a, key)), np.asarray(getattr(b, key))
        d = (x != y).reshape(x.shape[0], -1).any(axis=1)
        out = d if out is None else out | d
    return out


def assert_plans_agree(a, b, *, max_differing: int = 1, keys: tuple[str, ...] = ("status", "mask"),
                       atol: float = 0.2, rtol_cost: float = 0.1, atol_cost: float = 0.02) -> np.ndarray:
    """Two batched ``PlanResult`` s of the same problems from different programs: at most ``max_differing``
    problems differ in ``keys``; the others, where they succeeded, have control points within ``atol`` (m) and
    costs within ``rtol_cost`` / ``atol_cost``. Returns the (B,) mask of agreeing problems."""
    differ = differing(a, b, keys)
    assert differ.sum() <= max_differing, f"{differ.sum()} problems differ in {keys}: {np.flatnonzero(differ)}"
    ok = ~differ & np.asarray(a.success)
    np.testing.assert_allclose(np.asarray(a.control_points)[ok], np.asarray(b.control_points)[ok], atol=atol)
    np.testing.assert_allclose(np.asarray(a.cost)[ok], np.asarray(b.cost)[ok], rtol=rtol_cost, atol=atol_cost)
    return ~differ
