"""The experiments' problem families and how a command line names one (``FamilyConfig``): generated obstacle fields
(``problems.random_problems``), recorded problems (a ``problems.save_problems`` file) and maps cut from
SemanticKITTI-format voxel grids (``kitti_problems``).

A KITTI cut: a ``cut`` block (voxels of 0.2 m) of one ``voxels/NNNNNN.bin`` occupancy mask, starting in z at the
ground: the most common first free layer above each column's lowest occupied voxel (the road's top), so the
planner's floor (below layer 0) is the road and higher ground (kerbs, cars, walls) is an obstacle; upsampled by
``upsample`` per axis (0.2 m / 2 = the generated fields' 0.1 m). Cuts where fewer than ``min_ground`` of the
columns hold an occupied voxel (outside the scan's view) are drawn again. The start lies in the first and the goal in the
last ``band`` m along x, on layer 0 cells that are free after the planner's inflation (a cube of one voxel); no
path between them is guaranteed (a cut's NO_PATH plans are part of the family).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Literal

import numpy as np

from omega_jax.experiments.problems import Problems, load_problems, random_problems
from omega_jax.ssc.kitti import VOXEL_LABEL_BYTES, read_voxel_mask

__all__ = ["FAMILIES", "FamilyConfig", "kitti_files", "kitti_problems", "load_family"]

FAMILIES = ("generated", "recorded", "kitti")
_KITTI_VOXEL = 0.2  # m


@dataclasses.dataclass(frozen=True)
class FamilyConfig:
    """A problem family: ``kind`` (generated: seeded obstacle fields; recorded: the problems of a
    ``save_problems`` file at ``path``, those labelled ``label`` if given, the first ``count``, or all when count is
    0; kitti: ``count`` cuts of the voxel files under the directory ``path``), ``count`` problems, drawn with
    ``seed``."""

    kind: Literal["generated", "recorded", "kitti"] = "generated"
    count: int = 1000
    seed: int = 0
    path: str = ""
    """recorded: the .npz file; kitti: a directory searched for ``**/voxels/*.bin``"""
    label: str = ""
    """recorded: only the problems with this label (rollout.py --save-problems labels them "method|world kind",
    e.g. omega|dynamic); "": all"""


def _dilate(occ: np.ndarray, half: int) -> np.ndarray:
    """(X, Y, Z) bool dilated by a cube of half-width ``half`` voxels (as the planner's inflation; the grid's
    outside counts as free here)."""
    out = occ
    for axis in range(3):
        pad = [(0, 0)] * 3
        pad[axis] = (half, half)
        padded = np.pad(out, pad)
        out = np.any([np.take(padded, np.arange(off, off + occ.shape[axis]), axis=axis) for off in range(2 * half + 1)], 0)
    return out


def _ground_layer(block: np.ndarray, min_ground: float) -> int | None:
    """The most common first free layer above each column's lowest occupied voxel of ``block`` (X, Y, Z) bool; None
    where fewer than a fraction ``min_ground`` of the columns hold an occupied voxel (unobserved ground)."""
    nz = block.shape[2]
    has = block.any(-1)
    if has.mean() < max(min_ground, 1e-9):
        return None
    low = np.argmax(block, -1)
    above = ~block & (np.arange(nz) >= low[..., None])
    first = np.where(above.any(-1), np.argmax(above, -1), nz)
    return int(np.argmax(np.bincount(first[has], minlength=nz + 1)))


def kitti_files(root: str | os.PathLike) -> list[Path]:
    """The occupancy masks ``**/voxels/*.bin`` under ``root``, sorted; a FileNotFoundError naming root if none."""
    files = sorted(p for p in Path(root).glob("**/voxels/*.bin") if p.stat().st_size != VOXEL_LABEL_BYTES)
    if not files:
        raise FileNotFoundError(f"kitti_problems: no voxels/*.bin occupancy files under {root}")
    return files


def kitti_problems(root: str | os.PathLike, count: int, seed: int = 0, cut: tuple[int, int, int] = (32, 32, 8),
                   upsample: int = 2, band: float = 0.8, min_ground: float = 0.5, attempts: int = 20) -> Problems:
    """``count`` problems cut from the voxel files under ``root`` (module doc), drawn from
    ``np.random.default_rng(seed)``: grids ``cut`` x ``upsample`` voxels of 0.2 / ``upsample`` m, origin 0.
    A ValueError when ``attempts`` x ``count`` draws give fewer problems (cuts with less than ``min_ground`` of their
    columns observed, or without a free start or goal, are drawn again)."""
    files = kitti_files(root)
    rng = np.random.default_rng(seed)
    masks: dict[Path, np.ndarray] = {}
    res = _KITTI_VOXEL / upsample
    shape = tuple(n * upsample for n in cut)
    lanes = max(1, int(round(band / res)))
    occ, start, goal = [], [], []
    for _ in range(attempts * count):
        if len(occ) == count:
            break
        path = files[rng.integers(len(files))]
        mask = masks.setdefault(path, read_voxel_mask(path))
        i, j = (rng.integers(0, mask.shape[a] - cut[a] + 1) for a in (0, 1))
        block = mask[i:i + cut[0], j:j + cut[1]]
        k = _ground_layer(block, min_ground)
        if k is None or k + cut[2] > mask.shape[2]:
            continue
        grid = block[:, :, k:k + cut[2]]
        for axis in range(3):
            grid = np.repeat(grid, upsample, axis=axis)
        free = ~_dilate(grid, 1)[:, :, 0]
        ends = []
        for lo in (0, shape[0] - lanes):
            cells = np.argwhere(free[lo:lo + lanes]) + [lo, 0]
            if len(cells):
                ends.append((cells[rng.integers(len(cells))] + 0.5) * res)
        if len(ends) < 2:
            continue
        occ.append(grid)
        start.append([*ends[0], 0.5 * res])
        goal.append([*ends[1], 0.5 * res])
    if len(occ) < count:
        raise ValueError(f"kitti_problems: only {len(occ)} of {count} cuts of {len(files)} files under {root} had a "
                         f"ground and free start and goal cells after {attempts * count} draws")
    return Problems(occupancy=np.stack(occ), origin=np.zeros((count, 3)), resolution=np.full(count, res),
                    start=np.array(start), goal=np.array(goal))


def load_family(family: FamilyConfig) -> Problems:
    """The problems ``family`` names; a ValueError naming the bad field otherwise."""
    if family.count < 0:
        raise ValueError(f"--family.count {family.count}: must be >= 0")
    if family.label and family.kind != "recorded":
        raise ValueError(f"--family.label {family.label!r}: only recorded families have labels")
    if family.kind == "generated":
        if family.count == 0:
            raise ValueError("--family.count 0: generated families need a count")
        return random_problems(family.seed, family.count)
    if family.kind not in FAMILIES:
        raise ValueError(f"--family.kind {family.kind!r}: choose from {FAMILIES}")
    if not family.path:
        raise ValueError(f"--family.path: the {family.kind} family needs a path")
    if family.kind == "recorded":
        problems = load_problems(family.path)
        if family.label:
            have = [] if problems.labels is None else sorted(set(problems.labels.tolist()))
            if family.label not in have:
                raise ValueError(f"--family.label {family.label!r}: {family.path} has "
                                 f"{'labels ' + ', '.join(have) if have else 'no labels'}")
            problems = problems.subset(np.flatnonzero(problems.labels == family.label))
        return problems.subset(slice(0, family.count or len(problems)))
    return kitti_problems(family.path, family.count, family.seed)
