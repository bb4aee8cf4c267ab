"""A batch of planning problems (``Problems``: ``planner.plan``'s inputs with a leading axis) and the ``.npz`` file
problem sets are saved to and read from, e.g. the closed loop's planner calls recorded by ``rollout.py
--save-problems`` and read by the experiments' ``recorded`` family.

The file (``save_problems`` / ``load_problems``): ``occupancy_bits`` (np.packbits of the (B, X, Y, Z) bool
occupancy, C order) with ``occupancy_shape`` (4,) int64 beside it; ``origin`` (B, 3) m, ``resolution`` (B,) m,
``start``, ``goal`` (B, 3) m, ``start_vel`` (B, 3) m/s, ``start_acc`` (B, 3) m/s^2, ``goal_vel`` (B, 3) m/s, all
float32; ``movers`` (B, M, 5) float32 when the problems have moving obstacles; ``labels`` (B,) unicode when they
carry labels (where each problem came from). Reading it back needs nothing but numpy.
"""

from __future__ import annotations

import dataclasses
import io
import os
from pathlib import Path

import numpy as np

from omega_jax.runtime.files import write_atomic

__all__ = ["Problems", "load_problems", "save_problems"]

_ARRAYS = ("origin", "resolution", "start", "goal", "start_vel", "start_acc", "goal_vel")


@dataclasses.dataclass(frozen=True)
class Problems:
    """A batch of B planner inputs (``planner.plan``'s arguments, leading axis B): occupancy (B, X, Y, Z) bool (raw,
    not inflated; voxel (i, j, k) spans origin + [i, i + 1) x resolution per axis, the floor is the layer below
    k = 0), origin (B, 3) m, resolution (B,) m, start and goal (B, 3) m; start_vel (B, 3) m/s, start_acc
    (B, 3) m/s^2 and goal_vel (B, 3) m/s (None: zeros, from rest to rest); movers (B, M, 5) or None (no moving
    obstacles; ``planner.plan``'s layout: x, y m, vx, vy m/s, collision radius m); labels (B,) str or None: where
    each problem came from (e.g. ``"omega|dynamic"``, a recorded run's method and world kind)."""

    occupancy: np.ndarray
    origin: np.ndarray
    resolution: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    start_vel: np.ndarray | None = None
    start_acc: np.ndarray | None = None
    goal_vel: np.ndarray | None = None
    movers: np.ndarray | None = None
    labels: np.ndarray | None = None

    def __post_init__(self):
        for name in ("start_vel", "start_acc", "goal_vel"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros_like(np.asarray(self.start, float)))
        b = len(self.occupancy)
        for name in _ARRAYS + tuple(n for n in ("movers", "labels") if getattr(self, n) is not None):
            if len(getattr(self, name)) != b:
                raise ValueError(f"Problems: {name} has {len(getattr(self, name))} rows, occupancy {b}")

    def __len__(self) -> int:
        return len(self.occupancy)

    def subset(self, index) -> Problems:
        """The problems at ``index`` (an index array or slice along B)."""
        return dataclasses.replace(self, **{f.name: None if getattr(self, f.name) is None else getattr(self, f.name)[index]
                                            for f in dataclasses.fields(self)})

    def concatenate(self, other: Problems) -> Problems:
        """These problems followed by ``other`` (same grid shape; movers, and labels, on both or neither)."""
        return dataclasses.replace(self, **{f.name: None if getattr(self, f.name) is None else
                                            np.concatenate([getattr(self, f.name), getattr(other, f.name)])
                                            for f in dataclasses.fields(self)})


def save_problems(path: str | os.PathLike, problems: Problems) -> Path:
    """Writes ``problems`` to ``path`` (``.npz``, atomically; module doc): the occupancy bit-packed, every other
    array as float32, the labels (if any) as unicode."""
    occ = np.asarray(problems.occupancy, bool)
    arrays = {"occupancy_bits": np.packbits(occ.reshape(-1)), "occupancy_shape": np.array(occ.shape, np.int64)}
    arrays |= {name: np.asarray(getattr(problems, name), np.float32) for name in _ARRAYS}
    if problems.movers is not None:
        arrays["movers"] = np.asarray(problems.movers, np.float32)
    if problems.labels is not None:
        arrays["labels"] = np.asarray(problems.labels, str)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return write_atomic(path, buffer.getvalue())


def load_problems(path: str | os.PathLike) -> Problems:
    """The ``Problems`` a ``save_problems`` file holds (arrays as float64); a ValueError naming the file and the
    missing array or the bad shape otherwise."""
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
        labels = f["labels"] if "labels" in f else None
    return Problems(occupancy=occ, movers=movers, labels=labels, **arrays)
