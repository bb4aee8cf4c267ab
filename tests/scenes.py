"""Scenes the tests of several packages share, built by hand."""

import jax.numpy as jnp
import numpy as np

from omega_jax.geometry import primitives


def box_room(half: float, height: float) -> primitives.Scene:
    """Four walls enclosing [-half, half]^2 plus a floor, as a Scene built by hand."""
    t = 0.1
    pos = np.array([[half + t, 0, height / 2], [-half - t, 0, height / 2], [0, half + t, height / 2], [0, -half - t, height / 2]])
    size = np.array([[t, half + 2 * t, height / 2]] * 2 + [[half + 2 * t, t, height / 2]] * 2)
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    empty = primitives.Prims(f(np.zeros((0, 3))), f(np.zeros((0, 3, 3))), f(np.zeros((0, 3))), jnp.zeros(0, jnp.int32), jnp.zeros(0, bool))
    return primitives.Scene(
        plane=primitives.Prims(f([[0, 0, 0]]), f(np.eye(3)[None]), f([[0, 0, 0.1]]), jnp.array([1]), jnp.array([True])),
        box=primitives.Prims(f(pos), f(np.tile(np.eye(3), (4, 1, 1))), f(size), jnp.full(4, 2), jnp.ones(4, bool)),
        capsule=empty,
        cylinder=empty,
    )
