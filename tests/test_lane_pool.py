"""lane_pool: pooled runs of a while loop give each item the result of its own run, whatever the pool."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax import lane_pool


def _collatz_loop():
    """Steps of the Collatz map from n down to 1 (lengths 0 to over 100 for n < 100), and a float path sum."""
    return lane_pool.Loop(
        init=lambda x: (x["n"], jnp.int32(0), jnp.float32(0.0)),
        cond=lambda x, s: s[0] > 1,
        body=lambda x, s: (jnp.where(s[0] % 2 == 0, s[0] // 2, 3 * s[0] + 1), s[1] + 1, s[2] + x["w"] * s[0]),
        finish=lambda x, s: {"steps": s[1], "total": s[2], "id": x["id"]},
    )


def _reference(loop, xs, n):
    """One plain jitted while loop per item."""
    return [jax.jit(lambda x: lane_pool.run(loop, x))(jax.tree.map(lambda a: a[i], xs)) for i in range(n)]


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


def test_harvest_when_below_one_is_refused():
    loop = _collatz_loop()
    xs = {"n": jnp.arange(1, 5), "w": jnp.ones(4), "id": jnp.arange(4)}
    with pytest.raises(ValueError, match="harvest_when"):
        lane_pool.run_pooled(loop, xs, pool_size=2, harvest_when=0)
