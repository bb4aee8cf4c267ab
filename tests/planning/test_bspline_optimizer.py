"""The B-spline optimiser's collision check (the optimisation itself runs in every planner test)."""

import jax.numpy as jnp
import numpy as np

from omega_jax.planning.bspline_optimizer import check_trajectory
from omega_jax.planning.inflated_map import OccupancyMap

N = 12
MASK = jnp.arange(N) < 10


def _line():
    """A straight curve along x from 0.2 to 3.8 m at y = z = 1 m: 10 valid control points, dt 0.5 s (3.5 s)."""
    x = np.concatenate([[0.2, 0.2], np.linspace(0.2, 3.8, 6), [3.8, 3.8], [3.8, 3.8]])
    return jnp.asarray(np.stack([x, np.ones(N), np.ones(N)], 1), jnp.float32), jnp.float32(0.5)


def _map(*blocked_x):
    """A 4 x 2 x 2 m grid of 0.1 m voxels, the voxel columns at the given x (m) occupied on the line y = z = 1."""
    occupied = np.zeros((40, 20, 20), bool)
    for x in blocked_x:
        occupied[int(x / 0.1), 10, 10] = True
    return OccupancyMap(jnp.asarray(occupied), jnp.zeros(3, jnp.float32), jnp.float32(0.1))


def test_check_trajectory_reports_hits_early_hits_and_only_the_checked_fraction():
    q, dt = _line()
    assert [bool(v) for v in check_trajectory(_map(), q, MASK, dt, 256)] == [False, False]
    assert [bool(v) for v in check_trajectory(_map(3.0), q, MASK, dt, 256)] == [True, False]
    assert [bool(v) for v in check_trajectory(_map(0.25), q, MASK, dt, 256)] == [True, True]
    # 3.0 m is reached late: the first 2/3 of the duration stay short of it
    assert [bool(v) for v in check_trajectory(_map(3.0), q, MASK, dt, 256, 2.0 / 3.0)] == [False, False]


def test_check_trajectory_samples_movers_in_time():
    q, dt = _line()
    # A mover standing on the curve's end, and one that crosses the start before the robot gets there.
    standing = jnp.array([[3.8, 1.0, 0.0, 0.0, 0.3]])
    assert [bool(v) for v in check_trajectory(_map(), q, MASK, dt, 256, movers=standing)] == [True, False]
    gone = jnp.array([[1.5, 1.0, 0.0, 5.0, 0.3]])  # at x = 1.5 m at t = 0, leaving along y at 5 m/s
    assert [bool(v) for v in check_trajectory(_map(), q, MASK, dt, 256, movers=gone)] == [False, False]
