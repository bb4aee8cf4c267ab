"""Many runs of one while loop through a fixed pool of lanes that are refilled as runs end.

``jax.vmap`` of a ``lax.while_loop`` steps every lane until the slowest one ends: N runs of very different
lengths cost N lanes x the longest run. Here ``pool_size`` lanes step together and a lane whose run has ended
is handed the next item, so N runs cost about N x the mean run / pool_size steps of the pool, plus the tail of
the last runs. Every item goes through the same ``init``, ``body`` calls and ``finish`` as under ``run``.

A loop may also have a *rare* step: one that a run needs now and then after a ``body`` call (the optimiser's end
of a rebound round). Under ``vmap`` of ``run`` it runs, for every lane, in each step where any lane needs it; in a
pool, lanes that need it wait (their ``body`` is not called) until ``rare_when`` of them do, so it runs far less
often, each time for many lanes.

The planner's two loops (the kinodynamic search and the B-spline optimiser) are ``Loop`` s; ``planner.plan_batch``
runs them pooled.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

__all__ = ["Loop", "run", "run_pooled", "select", "when"]


@dataclasses.dataclass(frozen=True)
class Loop:
    """One run per item x: ``s = init(x)``; ``while cond(x, s): s = body(x, s)``, where after ``init`` and after
    each ``body`` call comes ``s = rare(x, s)`` if ``wants_rare(x, s)``; the result is ``finish(x, s)``. The
    functions see one item (no batch axis) and must be vmap-able. ``rare`` and ``wants_rare`` come together or not
    at all; ``wants_rare`` is false after ``rare``.

    one_pass: every run ends after one ``body`` call (a loop of fixed work, its iterations inside ``body``, and no
    rare step): ``run`` then calls ``body`` once without a while loop, and ``run_pooled`` finishes and refills the
    whole pool at each step (a batch in chunks of ``pool_size``)."""

    init: Callable[[Any], Any]
    cond: Callable[[Any, Any], jax.Array]
    body: Callable[[Any, Any], Any]
    finish: Callable[[Any, Any], Any]
    rare: Callable[[Any, Any], Any] | None = None
    wants_rare: Callable[[Any, Any], jax.Array] | None = None
    one_pass: bool = False

    def __post_init__(self):
        if (self.rare is None) != (self.wants_rare is None):
            raise ValueError("Loop: rare and wants_rare come together (both functions or both None)")
        if self.one_pass and self.rare is not None:
            raise ValueError("Loop: a one-pass loop has no rare step")


def when(pred: jax.Array, fn, state):
    """``fn(state)`` where ``pred``, else ``state``. Like ``lax.cond`` for one run, but under ``vmap``
    ``fn`` runs only when some lane of the batch needs it (a batched ``cond`` runs both branches always)."""
    return jax.lax.while_loop(lambda c: c[0], lambda c: (jnp.zeros_like(c[0]), fn(c[1])), (pred, state))[1]


def select(pred: jax.Array, fn, state):
    """``fn(state)`` where ``pred``, else ``state``, with ``fn`` computed always and no loop: ``when``'s
    counterpart for fixed-work code (under ``vmap`` the same as ``when`` where some lane needs ``fn``)."""
    return jax.tree.map(lambda new, old: jnp.where(pred, new, old), fn(state), state)


def _settle(loop: Loop, x, s):
    return s if loop.rare is None else when(loop.wants_rare(x, s), lambda s: loop.rare(x, s), s)


def run(loop: Loop, x):
    """The result of one item's run (jit-able; under ``vmap`` it is the plain batched while loop, or for a one-pass
    loop no loop at all)."""
    if loop.one_pass:
        return loop.finish(x, loop.body(x, loop.init(x)))

    def step(s):
        return _settle(loop, x, loop.body(x, s))

    s = jax.lax.while_loop(lambda s: loop.cond(x, s), step, _settle(loop, x, loop.init(x)))
    return loop.finish(x, s)


def _take(tree, index):
    return jax.tree.map(lambda a: a[index], tree)


def _put(tree, index, values):
    """``tree[index] = values`` along the leading axis; an index past the end is dropped."""
    return jax.tree.map(lambda a, v: a.at[index].set(v, mode="drop"), tree, values)


@dataclasses.dataclass(frozen=True)
class _Pool:
    """Static sizes: n items, p lanes, k lanes harvested (finished and refilled) per step at most, harvests
    only once w lanes have ended (or none is still running), the rare step only once r lanes of a full pool
    want it (that fraction of the lanes still running)."""

    n: int
    p: int
    k: int
    w: int
    r: int


def _harvest(loop: Loop, pool: _Pool, xs, count, carry, done):
    """Finish up to k ended lanes into the results and hand each the next item (or mark it idle)."""
    lane_x, lane_s, lane_item, next_item, out = carry
    (slots,) = jnp.nonzero(done, size=pool.k, fill_value=pool.p)
    taken = slots < pool.p
    lanes = jnp.minimum(slots, pool.p - 1)
    results = jax.vmap(loop.finish)(_take(lane_x, lanes), _take(lane_s, lanes))
    out = _put(out, jnp.where(taken, lane_item[lanes], pool.n), results)
    new_item = next_item + jnp.cumsum(taken) - 1
    refill = taken & (new_item < count)
    new_x = _take(xs, jnp.clip(new_item, 0, pool.n - 1))
    target = jnp.where(refill, lanes, pool.p)
    lane_x = _put(lane_x, target, new_x)
    lane_s = _put(lane_s, target, jax.vmap(loop.init)(new_x))
    lane_item = lane_item.at[jnp.where(taken, lanes, pool.p)].set(jnp.where(refill, new_item, -1), mode="drop")
    return lane_x, lane_s, lane_item, next_item + jnp.sum(refill), out


def _where(lanes: jax.Array, new, old):
    """Per lane (leading axis), ``new`` where ``lanes`` else ``old``."""
    return jax.tree.map(lambda a, b: jnp.where(lanes.reshape(lanes.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def _wanting(loop: Loop, lane_x, lane_s) -> jax.Array:
    if loop.rare is None:
        return jnp.zeros(jax.tree.leaves(lane_s)[0].shape[0], bool)
    return jax.vmap(loop.wants_rare)(lane_x, lane_s)


def run_pooled(loop: Loop, xs, *, pool_size: int, count=None, harvest: int | None = None,
               harvest_when: int | None = None, rare_when: int | None = None):
    """``results[i] = run(loop, xs[i])`` for the first ``count`` items of ``xs`` (leading axis N), through
    ``pool_size`` lanes (jit-able). Results past ``count`` (default N; it may be traced) are zeros.

    harvest: at most this many ended lanes are finished and refilled per step of the pool (default
    ``pool_size // 8``; a one-pass loop's: the whole pool, whatever is given): ``finish`` and ``init`` run on that
    many lanes in each step that harvests; the other ended lanes wait for the next.
    harvest_when: harvest only in the steps where at least this many lanes have ended (or no lane is still
    running; default: a quarter of ``harvest``); ended lanes wait idle until then. Fewer harvests run
    ``finish`` / ``init`` less often at the price of idle lanes; every item's result is the same whatever it is.
    rare_when: the loop's ``rare`` step runs only in the steps where at least this many lanes want it (default
    a sixteenth of the pool), or, once fewer lanes are running (ended ones not counted), that fraction of them;
    those lanes wait idle until then. The same trade, and again the results do not change.
    """
    for name, value in (("harvest_when", harvest_when), ("rare_when", rare_when)):
        if value is not None and value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    n = jax.tree.leaves(xs)[0].shape[0]
    p = max(1, min(pool_size, n))
    k = p if loop.one_pass else max(1, min(harvest or p // 8, p))
    pool = _Pool(n=n, p=p, k=k, w=min(harvest_when or max(1, k // 4), p), r=min(rare_when or max(1, p // 16), p))
    count = jnp.asarray(n if count is None else count, jnp.int32)
    first = jnp.arange(p)
    lane_x = _take(xs, first)
    lane_s = jax.vmap(loop.init)(lane_x)
    lane_item = jnp.where(first < count, first, -1)
    shapes = jax.eval_shape(loop.finish, _take(xs, 0), _take(lane_s, 0))
    out = jax.tree.map(lambda a: jnp.zeros((n, *a.shape), a.dtype), shapes)
    carry = (lane_x, lane_s, lane_item, jnp.minimum(count, p), out)

    def step(carry):
        lane_x, lane_s, lane_item, next_item, out = carry
        live = lane_item >= 0
        running = live & jax.vmap(loop.cond)(lane_x, lane_s) & ~_wanting(loop, lane_x, lane_s)
        lane_s = _where(running, jax.vmap(loop.body)(lane_x, lane_s), lane_s)
        if loop.rare is not None:
            wanting = live & _wanting(loop, lane_x, lane_s)
            busy = live & jax.vmap(loop.cond)(lane_x, lane_s) & ~wanting
            # The quorum is r of a full pool, scaled down as lanes stop running: in the tail, a lane waiting
            # for lanes that will never come would lengthen the whole run.
            go = jnp.any(wanting) & (jnp.sum(wanting) * pool.p >= pool.r * (jnp.sum(busy) + jnp.sum(wanting)))
            lane_s = jax.lax.cond(go, lambda s: _where(wanting, jax.vmap(loop.rare)(lane_x, s), s), lambda s: s, lane_s)
        still = jax.vmap(loop.cond)(lane_x, lane_s) | _wanting(loop, lane_x, lane_s)
        done = live & ~still
        ready = (jnp.sum(done) >= pool.w) | (jnp.any(done) & ~jnp.any(live & still))
        carry = (lane_x, lane_s, lane_item, next_item, out)
        return jax.lax.cond(ready, lambda c: _harvest(loop, pool, xs, count, c, done), lambda c: c, carry)

    # Runs that end at once (cond false after init) are harvested by the first step, which leaves them as they are.
    carry = jax.lax.while_loop(lambda c: jnp.any(c[2] >= 0), step, carry)
    return carry[4]
