"""Moving-obstacle gaps and hits against a plain numpy version."""

import jax.numpy as jnp
import numpy as np

from omega_jax.planning.movers import dynamic_hits, least_gaps, mover_gaps


def _case(seed=4):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-2, 2, size=(200, 3))
    t = rng.uniform(0, 3, size=200)
    movers = np.concatenate([rng.uniform(-2, 2, (4, 2)), rng.normal(scale=0.5, size=(4, 2)), np.full((4, 1), 0.7)], 1)
    at = movers[None, :, :2] + t[:, None, None] * movers[None, :, 2:4]
    gaps = np.linalg.norm(pos[:, None, :2] - at, axis=-1) - movers[None, :, 4]
    return pos, t, movers, gaps


def test_mover_gaps_brute_force():
    pos, t, movers, gaps = _case()
    got = mover_gaps(jnp.asarray(movers, jnp.float32), jnp.asarray(pos[:, :2], jnp.float32), jnp.asarray(t, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), gaps, atol=1e-5)


def test_dynamic_hits_brute_force_with_and_without_margin():
    pos, t, movers, gaps = _case()
    args = jnp.asarray(movers, jnp.float32), jnp.asarray(pos, jnp.float32), jnp.asarray(t, jnp.float32)
    for margin in (0.0, 0.3):
        expected = (gaps < margin).any(1)
        assert 10 < expected.sum() < 190
        np.testing.assert_array_equal(np.asarray(dynamic_hits(*args, margin)), expected)
    assert (gaps < 0.3).any(1).sum() > (gaps < 0.0).any(1).sum()
    assert not np.asarray(dynamic_hits(None, jnp.asarray(pos), jnp.asarray(t))).any()


def test_least_gaps_brute_force():
    pos, _, movers, _ = _case()
    t = np.linspace(0.0, 2.0, 9)
    at = movers[None, :, :2] + t[:, None, None] * movers[None, :, 2:4]
    expected = (np.linalg.norm(pos[:, None, None, :2] - at[None], axis=-1) - movers[None, None, :, 4]).min(axis=(1, 2))
    got = least_gaps(jnp.asarray(movers, jnp.float32), jnp.asarray(pos[:, :2], jnp.float32), 2.0, 9)
    np.testing.assert_allclose(np.asarray(got), expected, atol=1e-5)
    assert (expected < 0).any() and (expected > 0).any()
