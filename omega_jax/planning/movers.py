"""Moving obstacles predicted at constant velocity: the gaps and hits every planner stage tests them by.

A mover set is an (M, 5) array: x, y (m) at the planning call's t = 0, vx, vy (m/s) and the collision radius (m:
the mover's plus the robot's). Movers span the world's height, so every test is in xy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["dynamic_hits", "least_gaps", "mover_gaps"]

_EPS = 1e-9


def mover_gaps(movers: jax.Array, xy: jax.Array, t: jax.Array) -> jax.Array:
    """(K, M) distance (m) beyond each mover's collision radius of points xy (K, 2) at times t (K,) s."""
    at = movers[None, :, :2] + t[:, None, None] * movers[None, :, 2:4]
    d2 = jnp.sum((xy[:, None] - at) ** 2, -1)
    return jnp.sqrt(d2 + _EPS) - movers[None, :, 4]


def dynamic_hits(movers: jax.Array | None, pos: jax.Array, t: jax.Array, margin: float = 0.0) -> jax.Array:
    """(K,) whether samples pos (K, 3) m at times t (K,) s come within ``margin`` (m) of a mover's collision
    radius (``None``: no movers, no hits)."""
    if movers is None:
        return jnp.zeros(t.shape, bool)
    return jnp.any(mover_gaps(movers, pos[:, :2], t) < margin, axis=1)


def least_gaps(movers: jax.Array, xy: jax.Array, horizon: float, samples: int) -> jax.Array:
    """(K,) the least gap (m, as :func:`mover_gaps`) of fixed points xy (K, 2) to any mover over ``samples``
    uniform times in [0, horizon] s."""
    ts = jnp.linspace(0.0, horizon, samples)
    gaps = jax.vmap(lambda t: mover_gaps(movers, xy, jnp.full(xy.shape[0], t)))(ts)
    return jnp.min(gaps, axis=(0, 2))
