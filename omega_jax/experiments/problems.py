"""Planning problem sets: the seeded generated obstacle fields; the batch of planner inputs (``Problems``) and the
``.npz`` file recorded problems are saved to and read from (``save_problems`` / ``load_problems``) are
those of ``planning.problem_sets``, re-exported here.

Generated fields (``random_problems``, numpy, deterministic per seed): a 6.4 x 6.4 x 1.6 m grid at 0.1 m with
random pillars, half of them low enough to fly over; the start and goal sit on the floor at opposite ends, and a
free corridor (full height, ``corridor`` m wide) along a two-leg polyline through a random waypoint guarantees
that a ground path exists.

Recorded problems: any ``Problems``, e.g. the closed loop's planner calls (``rollout.py --save-problems``), in one
``.npz`` with the occupancy bit-packed; reading it back needs nothing of the loop.
"""

from __future__ import annotations

import numpy as np

from omega_jax.planning.problem_sets import Problems, load_problems, save_problems

__all__ = ["Problems", "load_problems", "random_problems", "save_problems"]


def _segment_distance(px, py, a, b):
    ab = b - a
    t = np.clip(((px - a[0]) * ab[0] + (py - a[1]) * ab[1]) / (ab @ ab), 0.0, 1.0)
    return np.hypot(px - a[0] - t * ab[0], py - a[1] - t * ab[1])


def random_problems(seed: int, count: int, shape=(64, 64, 16), resolution=0.1, pillars=14, corridor=0.7) -> Problems:
    """``count`` generated obstacle fields drawn from ``np.random.default_rng(seed)`` (module doc)."""
    rng = np.random.default_rng(seed)
    nx, ny, nz = shape
    centres = (np.arange(nx) + 0.5) * resolution, (np.arange(ny) + 0.5) * resolution
    px, py = np.meshgrid(*centres, indexing="ij")
    width, depth = nx * resolution, ny * resolution
    occ = np.zeros((count, *shape), bool)
    start = np.zeros((count, 3))
    goal = np.zeros((count, 3))
    for b in range(count):
        s = np.array([0.5, rng.uniform(0.8, depth - 0.8)])
        g = np.array([width - 0.5, rng.uniform(0.8, depth - 0.8)])
        w = np.array([rng.uniform(0.35, 0.65) * width, rng.uniform(0.8, depth - 0.8)])
        for _ in range(pillars):
            c = rng.uniform([1.2, 0.3], [width - 1.2, depth - 0.3])
            r = rng.uniform(0.15, 0.35)
            h = rng.uniform(0.3, 0.6) if rng.uniform() < 0.5 else nz * resolution
            foot = np.hypot(px - c[0], py - c[1]) <= r
            occ[b][foot, : int(round(h / resolution))] = True
        free = np.minimum(_segment_distance(px, py, s, w), _segment_distance(px, py, w, g)) <= corridor / 2
        occ[b][free] = False
        start[b] = [s[0], s[1], 0.5 * resolution]
        goal[b] = [g[0], g[1], 0.5 * resolution]
    return Problems(
        occupancy=occ,
        origin=np.zeros((count, 3)),
        resolution=np.full(count, resolution),
        start=start,
        goal=goal,
    )
