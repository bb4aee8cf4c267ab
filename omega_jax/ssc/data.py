"""SemanticKITTI SSC data pipeline: split index, point preprocessing, voxelization, a grain source, flips, batches.

The grid is the official one: 256 x 256 x 32 voxels of 0.2 m, origin (0, -25.6, -2) m in
the LiDAR frame, C order (X, Y, Z). Samples have static shapes (points padded to a cap, with a mask), so a
jitted train step never retraces. Everything here is numpy on the host; grain runs it in-process by default.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Sequence
from pathlib import Path

import grain
import numpy as np

from omega_jax.ssc import kitti

__all__ = [
    "KITTI_ORIGIN",
    "VOXEL_SIZE",
    "DataConfig",
    "Frame",
    "index_split",
    "crop_mask",
    "voxel_indices",
    "voxelize_points",
    "load_sample",
    "flip_sample",
    "augment",
    "SSCSource",
    "make_dataset",
]

KITTI_ORIGIN = (0.0, -25.6, -2.0)
VOXEL_SIZE = 0.2


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Grid, point cap, crop and label pyramid of the pipeline.

    origin: metres, the lower corner of the files' grid in the LiDAR frame (v1.0 data such as the mini sample
    needs z = -2.2, see README.md); grid_shape: the files' grid. crop_offset / crop_shape: voxels, a sub-box of
    that grid that samples are cut to (None: the whole grid); the offset must be a multiple of the largest
    pyramid scale so that the coarse labels stay aligned. max_points: the point cap after cropping (real scans
    keep 52k-59k points). crop_margin: metres kept clear of every face of the box, as SSC-RS does. scales:
    label pyramid factors.
    """

    origin: tuple[float, float, float] = KITTI_ORIGIN
    voxel_size: float = VOXEL_SIZE
    grid_shape: tuple[int, int, int] = kitti.GRID_SHAPE
    crop_offset: tuple[int, int, int] = (0, 0, 0)
    crop_shape: tuple[int, int, int] | None = None
    max_points: int = 100_000
    crop_margin: float = 1e-4
    scales: tuple[int, ...] = (2, 4, 8)

    def __post_init__(self):
        lo, shape = np.asarray(self.crop_offset), np.asarray(self.box_shape)
        if (lo < 0).any() or (lo + shape > np.asarray(self.grid_shape)).any():
            raise ValueError(f"DataConfig: crop_offset {self.crop_offset} + crop_shape {self.box_shape} leaves the "
                             f"grid {self.grid_shape}")
        if self.scales and (lo % max(self.scales)).any():
            raise ValueError(f"DataConfig: crop_offset {self.crop_offset} must be a multiple of {max(self.scales)}")

    @property
    def box_shape(self) -> tuple[int, int, int]:
        """voxels: the samples' grid (the crop, else the files' grid)."""
        return tuple(self.crop_shape) if self.crop_shape is not None else tuple(self.grid_shape)

    @property
    def box_origin(self) -> tuple[float, float, float]:
        """metres: the samples' lower corner."""
        # Rounded so that a crop's origin reads as the metres it is (-3.2, not -3.1999999999999993).
        return tuple(round(o + self.voxel_size * k, 9) for o, k in zip(self.origin, self.crop_offset))

    @property
    def upper(self) -> np.ndarray:
        """float64 (3,): metres, the samples' upper corner."""
        return np.asarray(self.box_origin) + self.voxel_size * np.asarray(self.box_shape)


@dataclasses.dataclass(frozen=True)
class Frame:
    """One voxel frame and the files that go with it (label paths are None on the test split)."""

    sequence: int
    frame: int
    scan: Path
    occupancy: Path
    point_labels: Path | None = None
    voxel_labels: Path | None = None
    invalid: Path | None = None


def index_split(
    root: str | os.PathLike, split: str, label_config: kitti.LabelConfig, frame_stride: int = 5
) -> tuple[Frame, ...]:
    """Every ``frame_stride``-th voxel frame of the split's sequences (from the yaml), paired by file name.

    Sequences of the split that are absent under ``root`` are skipped (a partial download or a synthetic set);
    no sequence at all is an error, and so is a voxel frame without its scan or, off the test split, without
    its point labels, voxel labels or invalid mask.
    """
    if split not in label_config.split:
        raise ValueError(f"split must be one of {sorted(label_config.split)}, got {split!r}")
    root = kitti.dataset_root(root)
    labelled = split != "test"
    frames = []
    present = [s for s in label_config.split[split] if kitti.sequence_dir(root, s).is_dir()]
    if not present:
        raise FileNotFoundError(f"{root}: none of the {split} sequences {label_config.split[split]} is present")
    for seq in present:
        seq_dir = kitti.sequence_dir(root, seq)
        for occupancy in sorted((seq_dir / "voxels").glob("*.bin")):
            if int(occupancy.stem) % frame_stride:
                continue
            name = occupancy.stem
            files = {"scan": seq_dir / "velodyne" / f"{name}.bin"}
            if labelled:
                files |= {
                    "point_labels": seq_dir / "labels" / f"{name}.label",
                    "voxel_labels": occupancy.with_suffix(".label"),
                    "invalid": occupancy.with_suffix(".invalid"),
                }
            for what, path in files.items():
                if not path.is_file():
                    raise FileNotFoundError(f"voxel frame {occupancy} has no {what.replace('_', ' ')} file {path}")
            frames.append(Frame(sequence=seq, frame=int(name), occupancy=occupancy, **files))
    return tuple(frames)


def crop_mask(points: np.ndarray, config: DataConfig = DataConfig()) -> np.ndarray:
    """bool (N,): points strictly inside the grid box shrunk by ``crop_margin`` on every face (SSC-RS)."""
    xyz = np.asarray(points)[:, :3]
    lo = np.asarray(config.box_origin) + config.crop_margin
    hi = config.upper - config.crop_margin
    return ((xyz > lo) & (xyz < hi)).all(axis=1)


def voxel_indices(points: np.ndarray, scale: float = 1.0, config: DataConfig = DataConfig()) -> np.ndarray:
    """int32 (N, 3) voxel index of each point at ``scale`` (grid floor(n / scale) per axis), as SSC-RS computes it.

    Meant for cropped points; indices of points outside the box fall outside the grid.
    """
    xyz = np.asarray(points, np.float64)[:, :3]
    lo, hi = np.asarray(config.box_origin), config.upper
    cells = np.floor(np.asarray(config.box_shape) / scale)
    return np.floor((xyz - lo) / (hi - lo) * cells).astype(np.int32)


def voxelize_points(
    points: np.ndarray,
    origin: tuple[float, float, float] = KITTI_ORIGIN,
    voxel_size: float = VOXEL_SIZE,
    shape: tuple[int, int, int] = kitti.GRID_SHAPE,
) -> np.ndarray:
    """bool ``shape``: voxels (``voxel_size`` m, lower corner ``origin`` m) that hold at least one point.

    points: (N, >=3), x, y, z in metres. Points outside the grid are dropped.
    """
    idx = np.floor((np.asarray(points, np.float64)[:, :3] - np.asarray(origin)) / voxel_size).astype(np.int64)
    inside = ((idx >= 0) & (idx < np.asarray(shape))).all(axis=1)
    grid = np.zeros(shape, bool)
    grid[tuple(idx[inside].T)] = True
    return grid


def _cut(config: DataConfig, grid: np.ndarray) -> np.ndarray:
    """The crop box of a files'-grid array (a view)."""
    return grid[tuple(slice(o, o + n) for o, n in zip(config.crop_offset, config.box_shape))]


def load_sample(frame: Frame, label_config: kitti.LabelConfig, config: DataConfig = DataConfig()) -> dict[str, np.ndarray]:
    """Reads one frame into fixed-shape arrays.

    points float32 (P, 4) cropped to the box and zero-padded to P = max_points, point_mask bool (P,); occupancy
    uint8 (X, Y, Z) from ``voxels/*.bin``, cut to ``config.box_shape``; sequence, frame int32 scalars. Off the test split also point_labels uint8
    (P,) in 0..19 (padding 255), label uint8 (X, Y, Z) in 0..19 with ignored and invalid voxels 255, and
    label_1_{f} uint8 (X/f, Y/f, Z/f) for each pyramid factor f.
    """
    if tuple(config.grid_shape) != kitti.GRID_SHAPE:
        raise ValueError(f"load_sample reads the official {kitti.GRID_SHAPE} files, config has {config.grid_shape}")
    points = kitti.read_scan(frame.scan)
    keep = crop_mask(points, config)
    count = int(keep.sum())
    if count > config.max_points:
        raise ValueError(f"{frame.scan}: {count} points inside the grid exceed DataConfig.max_points={config.max_points}")
    cap = config.max_points
    sample = {
        "points": np.zeros((cap, 4), np.float32),
        "point_mask": np.arange(cap) < count,
        "occupancy": _cut(config, kitti.read_voxel_mask(frame.occupancy)).astype(np.uint8),
        "sequence": np.int32(frame.sequence),
        "frame": np.int32(frame.frame),
    }
    sample["points"][:count] = points[keep]
    if frame.voxel_labels is None:
        return sample
    semantic, _ = kitti.split_point_labels(kitti.read_point_labels(frame.point_labels, num_points=len(points)))
    sample["point_labels"] = np.full(cap, kitti.IGNORE, np.uint8)
    sample["point_labels"][:count] = label_config.to_learning(semantic[keep], source=str(frame.point_labels))
    label = label_config.to_completion(kitti.read_voxel_labels(frame.voxel_labels), source=str(frame.voxel_labels))
    label[kitti.read_voxel_mask(frame.invalid)] = kitti.IGNORE
    sample["label"] = label = np.ascontiguousarray(_cut(config, label))
    for factor, level in kitti.label_pyramid(label, config.scales).items():
        sample[f"label_1_{factor}"] = level
    return sample


def flip_sample(sample: dict[str, np.ndarray], flip_x: bool, flip_y: bool, config: DataConfig = DataConfig()) -> dict:
    """Mirrors every grid along X and/or Y (array axes 0, 1) and the valid points with it (x -> x0 + x1 - x)."""
    axes = tuple(a for a, on in ((0, flip_x), (1, flip_y)) if on)
    if not axes:
        return dict(sample)
    out = {k: np.flip(v, axes).copy() if v.ndim == 3 else v for k, v in sample.items()}
    points = sample["points"].copy()
    mirror = np.asarray(config.box_origin) + config.upper
    for axis in axes:
        points[:, axis] = np.where(sample["point_mask"], mirror[axis] - points[:, axis], 0.0)
    out["points"] = points
    return out


def augment(sample: dict[str, np.ndarray], rng: np.random.Generator, config: DataConfig = DataConfig()) -> dict:
    """Train-time transform: flip none / X / Y / both with probability 1/4 each, then shuffle the valid points."""
    flip = int(rng.integers(4))
    out = flip_sample(sample, flip_x=bool(flip & 1), flip_y=bool(flip & 2), config=config)
    count = int(sample["point_mask"].sum())
    order = np.concatenate([rng.permutation(count), np.arange(count, len(sample["point_mask"]))])
    for key in ("points", "point_labels"):
        if key in out:
            out[key] = out[key][order]
    return out


class SSCSource(grain.sources.RandomAccessDataSource):
    """grain random-access source over indexed frames; ``source[i]`` is :func:`load_sample` of frame i."""

    def __init__(self, frames: Sequence[Frame], label_config: kitti.LabelConfig, config: DataConfig = DataConfig()):
        self.frames = tuple(frames)
        self.label_config = label_config
        self.config = config

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        return load_sample(self.frames[index], self.label_config, self.config)

    def __repr__(self) -> str:
        return f"SSCSource({len(self.frames)} frames)"


def make_dataset(
    frames: Sequence[Frame],
    label_config: kitti.LabelConfig,
    config: DataConfig = DataConfig(),
    *,
    batch_size: int,
    train: bool,
    seed: int = 0,
    epochs: int | None = 1,
) -> grain.MapDataset:
    """Batched grain MapDataset over ``epochs`` passes (None: endless).

    Train reshuffles the frames every epoch and applies :func:`augment` with a generator drawn per element, all
    deterministic for ``seed``. Batches stack every key along a new leading axis and drop the remainder, so every
    batch has the same shape. It runs in the calling process; ``.to_iter_dataset().mp_prefetch(...)`` adds
    worker processes.
    """
    ds = grain.MapDataset.source(SSCSource(frames, label_config, config))
    if train:
        ds = ds.shuffle(seed=seed)
    ds = ds.repeat(epochs)
    if train:
        ds = ds.random_map(functools.partial(augment, config=config), seed=seed)
    return ds.batch(batch_size, drop_remainder=True)
