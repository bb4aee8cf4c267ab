"""Planning problem sets: a batch of planner inputs (``Problems``), the seeded generated obstacle fields, and the
``.npz`` file recorded problems are saved to and read from.

Generated fields (``random_problems``, numpy, deterministic per seed): a 6.4 x 6.4 x 1.6 m grid at 0.1 m with
random pillars, half of them low enough to fly over; the start and goal sit on the floor at opposite ends, and a
free corridor (full height, ``corridor`` m wide) along a two-leg polyline through a random waypoint guarantees
that a ground path exists.

Recorded problems (``save_problems`` / ``load_problems``): any ``Problems``, e.g. the closed loop's planner calls
(``loop.state.PlanProblem``'s fields with the map's resolution), in one ``.npz`` with the occupancy bit-packed;
reading it back needs nothing of the loop.
"""

from __future__ import annotations

import dataclasses
import io
import os
from pathlib import Path

import numpy as np

from omega_jax.ssc.kitti import write_atomic

__all__ = ["Problems", "load_problems", "random_problems", "save_problems"]

_ARRAYS = ("origin", "resolution", "start", "goal", "start_vel", "start_acc", "goal_vel")


@dataclasses.dataclass(frozen=True)
class Problems:
    """A batch of B planner inputs (``planner.plan``'s arguments, leading axis B): occupancy (B, X, Y, Z) bool (raw,
    not inflated), origin (B, 3) m, resolution (B,) m, start and goal (B, 3) m; start_vel (B, 3) m/s, start_acc
    (B, 3) m/s^2 and goal_vel (B, 3) m/s (None: zeros, from rest to rest); movers (B, M, 5) or None (no moving
    obstacles; ``planner.plan``'s layout)."""

    occupancy: np.ndarray
    origin: np.ndarray
    resolution: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    start_vel: np.ndarray | None = None
    start_acc: np.ndarray | None = None
    goal_vel: np.ndarray | None = None
    movers: np.ndarray | None = None

    def __post_init__(self):
        for name in ("start_vel", "start_acc", "goal_vel"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros_like(np.asarray(self.start, float)))
        b = len(self.occupancy)
        for name in _ARRAYS + (("movers",) if self.movers is not None else ()):
            if len(getattr(self, name)) != b:
                raise ValueError(f"Problems: {name} has {len(getattr(self, name))} rows, occupancy {b}")

    def __len__(self) -> int:
        return len(self.occupancy)

    def subset(self, index) -> Problems:
        """The problems at ``index`` (an index array or slice along B)."""
        return dataclasses.replace(self, **{f.name: None if getattr(self, f.name) is None else getattr(self, f.name)[index]
                                            for f in dataclasses.fields(self)})

    def concatenate(self, other: Problems) -> Problems:
        """These problems followed by ``other`` (same grid shape; movers on both or neither)."""
        return dataclasses.replace(self, **{f.name: None if getattr(self, f.name) is None else
                                            np.concatenate([getattr(self, f.name), getattr(other, f.name)])
                                            for f in dataclasses.fields(self)})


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


def save_problems(path: str | os.PathLike, problems: Problems) -> Path:
    """Writes ``problems`` to ``path`` (``.npz``, atomically): the occupancy bit-packed (np.packbits of the
    (B, X, Y, Z) array, its shape beside it), every other array as float32."""
    occ = np.asarray(problems.occupancy, bool)
    arrays = {"occupancy_bits": np.packbits(occ.reshape(-1)), "occupancy_shape": np.array(occ.shape, np.int64)}
    arrays |= {name: np.asarray(getattr(problems, name), np.float32) for name in _ARRAYS}
    if problems.movers is not None:
        arrays["movers"] = np.asarray(problems.movers, np.float32)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return write_atomic(path, buffer.getvalue())


def load_problems(path: str | os.PathLike) -> Problems:
    """The ``Problems`` a ``save_problems`` file holds; a ValueError naming the file and the missing array or the
    bad shape otherwise."""
    with np.load(path) as f:
        missing = [k for k in ("occupancy_bits", "occupancy_shape", *_ARRAYS) if k not in f]
        if missing:
            raise ValueError(f"{path}: not a problems file (no {', '.join(missing)})")
        shape = tuple(int(n) for n in f["occupancy_shape"])
        if len(shape) != 4:
            raise ValueError(f"{path}: occupancy_shape {shape} is not (B, X, Y, Z)")
        occ = np.unpackbits(f["occupancy_bits"], count=int(np.prod(shape))).reshape(shape).astype(bool)
        arrays = {name: f[name].astype(np.float64) for name in _ARRAYS}
        movers = f["movers"].astype(np.float64) if "movers" in f else None
    return Problems(occupancy=occ, movers=movers, **arrays)
