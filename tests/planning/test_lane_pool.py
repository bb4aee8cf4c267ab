"""lane_pool: pooled runs of a while loop give each item the result of its own run, whatever the pool."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.planning import lane_pool


def _collatz_loop():
    """Steps of the Collatz map from n down to 1 (lengths 0 to over 100 for n < 100), and a float path sum."""
    return lane_pool.Loop(
        init=lambda x: (x["n"], jnp.int32(0), jnp.float32(0.0)),
        cond=lambda x, s: s[0] > 1,
        body=lambda x, s: (jnp.where(s[0] % 2 == 0, s[0] // 2, 3 * s[0] + 1), s[1] + 1, s[2] + x["w"] * s[0]),
        finish=lambda x, s: {"steps": s[1], "total": s[2], "id": x["id"]},
    )


def _collatz_with_rare_loop():
    """The Collatz loop with its odd steps (3n + 1) as the rare step, wanted wherever n is odd and above 1, after
    ``init`` too: the body only halves. Run right, it is the plain loop step for step; a rare step run twice or
    skipped, or a body step on an odd n, changes the count or the sum."""
    def wants(n):
        return (n % 2 == 1) & (n > 1)

    def halve(x, s):
        halved = s[0] // 2, s[1] + 1, s[2] + x["w"] * s[0], wants(s[0] // 2)
        return jax.tree.map(lambda a, b: jnp.where(s[0] % 2 == 0, a, b), halved, (s[0], s[1] - 1000, s[2], s[3]))

    return lane_pool.Loop(
        init=lambda x: (x["n"], jnp.int32(0), jnp.float32(0.0), wants(x["n"])),
        cond=lambda x, s: s[0] > 1,
        body=halve,
        finish=lambda x, s: {"steps": s[1], "total": s[2], "id": x["id"]},
        rare=lambda x, s: (3 * s[0] + 1, s[1] + 1, s[2] + x["w"] * s[0], jnp.bool_(False)),
        wants_rare=lambda x, s: s[3],
    )


def _reference(loop, xs, n):
    """One plain jitted while loop per item."""
    return [jax.jit(lambda x: lane_pool.run(loop, x))(jax.tree.map(lambda a: a[i], xs)) for i in range(n)]


@pytest.mark.cross_program
@pytest.mark.parametrize(("pool", "harvest", "count", "when"), [
    (8, 1, 57, 1), (8, 3, 40, 1), (57, None, 57, 1), (100, 2, 5, 1), (1, None, 57, 1), (8, 8, 0, 1),
    # Harvests that wait for several ended lanes, more than are harvested at once, more than the pool.
    (8, 3, 57, 3), (8, 2, 40, 5), (16, None, 57, 40), (16, 4, 57, None), (8, None, 30, None),
])
def test_pooled_runs_equal_separate_runs(pool, harvest, count, when):
    loop = _collatz_loop()
    n = jnp.asarray(np.random.default_rng(0).permutation(np.arange(1, 58)), jnp.int32)  # includes n = 1: ends at once
    xs = {"n": n, "w": jnp.linspace(0.5, 1.5, 57, dtype=jnp.float32), "id": jnp.arange(57)}
    pooled = jax.jit(lambda xs, c: lane_pool.run_pooled(loop, xs, pool_size=pool, harvest=harvest, count=c,
                                                        harvest_when=when))(xs, count)
    ref = _reference(loop, xs, count)
    for i, r in enumerate(ref):
        assert int(pooled["steps"][i]) == int(r["steps"]) and int(pooled["id"][i]) == i
        # The float sum is the same sequence of additions, per lane, as the separate run's.
        assert float(pooled["total"][i]) == pytest.approx(float(r["total"]), rel=1e-6)
    # Items past ``count`` are never run: their results stay zero.
    assert not np.any(np.asarray(pooled["steps"][count:])) and not np.any(np.asarray(pooled["id"][count:]))


@pytest.mark.cross_program
@pytest.mark.parametrize(("pool", "harvest", "when", "rare"), [
    (8, 1, 1, 1), (8, 3, 2, 3), (16, None, None, 8), (16, 4, 3, 40), (57, None, 1, 20), (1, None, 1, 2),
])
def test_pooled_runs_with_a_rare_step_equal_separate_runs(pool, harvest, when, rare):
    # Lanes that want the rare step wait (body not called) until ``rare`` of them do, or no other lane is stepping.
    loop = _collatz_with_rare_loop()
    n = jnp.asarray(np.random.default_rng(1).permutation(np.arange(1, 58)), jnp.int32)
    xs = {"n": n, "w": jnp.linspace(0.5, 1.5, 57, dtype=jnp.float32), "id": jnp.arange(57)}
    pooled = jax.jit(lambda xs: lane_pool.run_pooled(loop, xs, pool_size=pool, harvest=harvest, harvest_when=when,
                                                     rare_when=rare))(xs)
    ref = _reference(loop, xs, 57)
    plain = _reference(_collatz_loop(), xs, 57)
    for i, (r, p) in enumerate(zip(ref, plain)):
        assert int(pooled["steps"][i]) == int(r["steps"]) and int(pooled["id"][i]) == i
        assert float(pooled["total"][i]) == pytest.approx(float(r["total"]), rel=1e-6)
        # The reference itself is the plain loop, step for step (a body call on an odd n would cost 1,000 steps).
        assert int(r["steps"]) == int(p["steps"])
        assert float(r["total"]) == pytest.approx(float(p["total"]), rel=1e-6)
    # Under vmap, the rare step runs in the steps where any lane wants it: the same results again.
    batched = jax.jit(jax.vmap(lambda x: lane_pool.run(loop, x)))(xs)
    jax.tree.map(np.testing.assert_array_equal, batched, jax.tree.map(lambda *a: np.stack(a), *ref))


def test_when_is_a_cond_that_vmap_skips_when_no_lane_needs_it():
    calls = []

    def double(x):
        jax.debug.callback(lambda: calls.append(1))
        return 2 * x + 1

    x = jnp.arange(4.0)
    batched = jax.jit(jax.vmap(lambda p, v: lane_pool.when(p, double, v)))
    np.testing.assert_array_equal(batched(jnp.array([True, False, True, False]), x), [1.0, 1.0, 5.0, 3.0])
    assert calls
    calls.clear()
    np.testing.assert_array_equal(batched(jnp.zeros(4, bool), x), x)
    jax.effects_barrier()
    assert not calls
    assert float(lane_pool.when(True, double, 3.0)) == 7.0 and float(lane_pool.when(False, double, 3.0)) == 3.0


@pytest.mark.parametrize("keyword", ["harvest_when", "rare_when"])
def test_waits_below_one_are_refused(keyword):
    loop = _collatz_loop()
    xs = {"n": jnp.arange(1, 5), "w": jnp.ones(4), "id": jnp.arange(4)}
    with pytest.raises(ValueError, match=keyword):
        lane_pool.run_pooled(loop, xs, pool_size=2, **{keyword: 0})


def test_a_rare_step_needs_its_predicate():
    with pytest.raises(ValueError, match="rare and wants_rare"):
        lane_pool.Loop(init=lambda x: x, cond=lambda x, s: False, body=lambda x, s: s, finish=lambda x, s: s,
                       rare=lambda x, s: s)


def _collatz_one_pass_loop(steps: int = 120):
    """The Collatz loop as a loop of fixed work: ``steps`` map steps in one ``body`` call (a scan; steps past 1
    leave the state as it is), so every run ends after one call."""
    inner = _collatz_loop()

    def body(x, s):
        def step(s, _):
            return jax.tree.map(lambda a, b: jnp.where(s[0] > 1, a, b), inner.body(x, s), s), None

        return jax.lax.scan(step, s, None, length=steps)[0]

    return lane_pool.Loop(init=inner.init, cond=inner.cond, body=body, finish=inner.finish, one_pass=True)


@pytest.mark.cross_program
@pytest.mark.parametrize(("pool", "harvest", "count"), [(8, None, 57), (8, 1, 40), (57, None, 57), (100, 2, 5)])
def test_a_one_pass_loop_runs_without_a_while_loop_and_pools_in_whole_chunks(pool, harvest, count):
    loop = _collatz_one_pass_loop()
    n = jnp.asarray(np.random.default_rng(2).permutation(np.arange(1, 58)), jnp.int32)  # all end within 120 steps
    xs = {"n": n, "w": jnp.linspace(0.5, 1.5, 57, dtype=jnp.float32), "id": jnp.arange(57)}
    x0 = jax.tree.map(lambda a: a[0], xs)
    assert "while[" not in str(jax.make_jaxpr(lambda x: lane_pool.run(loop, x))(x0))
    ref = _reference(_collatz_loop(), xs, count)
    pooled = jax.jit(lambda xs: lane_pool.run_pooled(loop, xs, pool_size=pool, harvest=harvest, count=count))(xs)
    for i, r in enumerate(ref):
        assert int(pooled["steps"][i]) == int(r["steps"]) and int(pooled["id"][i]) == i
        assert float(pooled["total"][i]) == pytest.approx(float(r["total"]), rel=1e-6)
    assert not np.any(np.asarray(pooled["id"][count:]))
    # Each step of the pool finishes and refills all its lanes (``harvest`` is overridden): ceil(count / pool)
    # steps, each one vmapped body call (a debug callback under vmap runs once for the batch).
    calls = []
    counted = dataclasses.replace(loop, body=lambda x, s: (jax.debug.callback(lambda: calls.append(1)), loop.body(x, s))[1])
    jax.block_until_ready(jax.jit(lambda xs: lane_pool.run_pooled(counted, xs, pool_size=pool, harvest=harvest,
                                                                   count=count))(xs))
    jax.effects_barrier()
    assert len(calls) == -(-count // min(pool, 57))


def test_a_one_pass_loop_has_no_rare_step():
    with pytest.raises(ValueError, match="one-pass"):
        lane_pool.Loop(init=lambda x: x, cond=lambda x, s: False, body=lambda x, s: s, finish=lambda x, s: s,
                       rare=lambda x, s: s, wants_rare=lambda x, s: False, one_pass=True)
