"""SemanticKITTI on-disk format: readers and writers, the label config, multi-scale targets, submissions.

Layout (``dataset/sequences/XX/``): ``velodyne/NNNNNN.bin`` float32 (x, y, z, remission)
per point; ``labels/NNNNNN.label`` uint32 per point (semantic = lower 16 bits, instance = upper 16);
``voxels/NNNNNN.{bin,invalid,occluded}`` 256x256x32 bits packed MSB first in C order (X, Y, Z), z fastest;
``voxels/NNNNNN.label`` uint16 raw ids per voxel. Every reader checks the exact byte count and names the file in
its error; every writer writes a temporary file next to the target and renames it, so a crash never leaves a
half-written file behind.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from types import MappingProxyType

import numpy as np
import yaml

from omega_jax.runtime.files import write_atomic  # re-exported: the package's writers use it from here too

__all__ = [
    "GRID_SHAPE",
    "NUM_VOXELS",
    "NUM_CLASSES",
    "IGNORE",
    "MASK_BYTES",
    "VOXEL_LABEL_BYTES",
    "LabelConfig",
    "load_label_config",
    "write_atomic",
    "pack_bits",
    "unpack_bits",
    "read_scan",
    "write_scan",
    "read_point_labels",
    "write_point_labels",
    "split_point_labels",
    "read_voxel_mask",
    "write_voxel_mask",
    "read_voxel_labels",
    "write_voxel_labels",
    "label_pyramid",
    "downsample_labels",
    "dataset_root",
    "sequence_dir",
    "prediction_path",
    "write_prediction",
    "validate_submission",
    "SubmissionError",
]

GRID_SHAPE = (256, 256, 32)
NUM_VOXELS = 256 * 256 * 32
NUM_CLASSES = 20
IGNORE = 255
MASK_BYTES = NUM_VOXELS // 8
VOXEL_LABEL_BYTES = NUM_VOXELS * 2
_SCAN_POINT_BYTES = 16


# ----------------------------------------------------------------------------------------------------------------
# Label configuration


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    """The parsed semantic-kitti.yaml. Mappings are read-only; lookups are built once per config."""

    labels: Mapping[int, str]
    color_map: Mapping[int, tuple[int, int, int]]
    learning_map: Mapping[int, int]
    learning_map_inv: Mapping[int, int]
    split: Mapping[str, tuple[int, ...]]

    @property
    def num_classes(self) -> int:
        return len(self.learning_map_inv)

    @property
    def class_names(self) -> tuple[str, ...]:
        """Names of the learning classes 0..19 (0 = "unlabeled", i.e. empty in completion)."""
        return tuple(self.labels[self.learning_map_inv[c]] for c in range(self.num_classes))

    @property
    def class_colors_rgb(self) -> np.ndarray:
        """uint8 (20, 3) RGB colour of each learning class (the yaml stores BGR)."""
        bgr = np.array([self.color_map[self.learning_map_inv[c]] for c in range(self.num_classes)], np.uint8)
        return bgr[:, ::-1].copy()

    @functools.cached_property
    def learning_lut(self) -> np.ndarray:
        """int16 lookup raw id -> class 0..19, -1 for ids absent from the config (size max id + 100, as official)."""
        lut = np.full(max(self.learning_map) + 100, -1, np.int16)
        lut[list(self.learning_map)] = list(self.learning_map.values())
        lut.flags.writeable = False
        return lut

    @functools.cached_property
    def completion_lut(self) -> np.ndarray:
        """int16 lookup raw id -> completion class: 0 only for raw 0 (empty), 255 for other ids mapping to 0."""
        lut = self.learning_lut.copy()
        lut[lut == 0] = IGNORE
        lut[0] = 0
        lut.flags.writeable = False
        return lut

    def _lookup(self, lut: np.ndarray, raw: np.ndarray, source: str) -> np.ndarray:
        raw = np.asarray(raw)
        in_range = (raw >= 0) & (raw < lut.shape[0])
        out = lut[np.where(in_range, raw, 0)]
        bad = ~in_range | (out < 0)
        if bad.any():
            unknown = np.unique(raw[bad])
            raise ValueError(
                f"{source}: unknown raw label id(s) {unknown[:10].tolist()} in {int(bad.sum())} entries; "
                f"known ids are {sorted(self.learning_map)}"
            )
        return out.astype(np.uint8)

    def to_learning(self, raw: np.ndarray, source: str = "labels") -> np.ndarray:
        """Raw ids (any int array) -> uint8 classes 0..19 by learning_map (unlabeled -> 0), for point labels."""
        return self._lookup(self.learning_lut, raw, source)

    def to_completion(self, raw: np.ndarray, source: str = "voxel labels") -> np.ndarray:
        """Raw ids -> uint8 completion classes: 0 empty, 1..19, 255 ignore."""
        return self._lookup(self.completion_lut, raw, source)

    def to_raw(self, classes: np.ndarray, source: str = "predictions") -> np.ndarray:
        """Classes 0..19 -> uint16 raw ids by learning_map_inv."""
        classes = np.asarray(classes)
        if classes.size and (classes.min() < 0 or classes.max() >= self.num_classes):
            raise ValueError(f"{source}: classes must lie in 0..{self.num_classes - 1}, got {classes.min()}..{classes.max()}")
        inv = np.array([self.learning_map_inv[c] for c in range(self.num_classes)], np.uint16)
        return inv[classes]


def load_label_config(path: str | os.PathLike | None = None) -> LabelConfig:
    """Parses a semantic-kitti.yaml; ``None`` reads the copy shipped in the package."""
    if path is None:
        text = resources.files("omega_jax.ssc").joinpath("semantic-kitti.yaml").read_text()
        source = "omega_jax/ssc/semantic-kitti.yaml"
    else:
        text = Path(path).read_text()
        source = str(path)
    data = yaml.safe_load(text)
    missing = {"labels", "color_map", "learning_map", "learning_map_inv", "split"} - set(data)
    if missing:
        raise ValueError(f"{source}: label config lacks the key(s) {sorted(missing)}")
    def frozen(d: dict, value=int) -> Mapping:
        return MappingProxyType({int(k): value(v) for k, v in d.items()})

    inv = frozen(data["learning_map_inv"])
    if sorted(inv) != list(range(len(inv))):
        raise ValueError(f"{source}: learning_map_inv keys must be 0..{len(inv) - 1}, got {sorted(inv)}")
    return LabelConfig(
        labels=frozen(data["labels"], str),
        color_map=frozen(data["color_map"], lambda c: tuple(int(x) for x in c)),
        learning_map=frozen(data["learning_map"]),
        learning_map_inv=inv,
        split=MappingProxyType({k: tuple(int(s) for s in v) for k, v in data["split"].items()}),
    )


# ----------------------------------------------------------------------------------------------------------------
# Bit packing and raw file access


def pack_bits(mask: np.ndarray) -> np.ndarray:
    """bool (..) -> uint8 (size / 8,): C-order flattening, 8 voxels per byte, first voxel in bit 7 (MSB)."""
    flat = np.asarray(mask, bool).reshape(-1)
    if flat.size % 8:
        raise ValueError(f"pack_bits: {flat.size} voxels is not a multiple of 8")
    return np.packbits(flat, bitorder="big")


def unpack_bits(packed: np.ndarray, shape: tuple[int, ...] = GRID_SHAPE) -> np.ndarray:
    """uint8 bytes -> bool ``shape``; inverse of :func:`pack_bits`."""
    return np.unpackbits(np.asarray(packed, np.uint8), bitorder="big").astype(bool).reshape(shape)


def _read_bytes(path: str | os.PathLike, what: str, expected: int | None = None, multiple: int | None = None) -> bytes:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} file not found")
    data = path.read_bytes()
    if expected is not None and len(data) != expected:
        kind = "truncated" if len(data) < expected else "oversized"
        raise ValueError(f"{path}: {kind} {what} file: expected {expected} bytes, got {len(data)}")
    if multiple is not None and len(data) % multiple:
        whole = len(data) // multiple * multiple
        raise ValueError(
            f"{path}: truncated {what} file: {len(data)} bytes is not a multiple of {multiple} "
            f"(expected {whole} or {whole + multiple} bytes)"
        )
    return data


def _check_shape(array: np.ndarray, shape: tuple, name: str, path) -> None:
    if array.shape != tuple(shape):
        raise ValueError(f"{path}: {name} must have shape {tuple(shape)}, got {array.shape}")


def read_scan(path: str | os.PathLike) -> np.ndarray:
    """``velodyne/*.bin`` -> float32 (N, 4): x, y, z in metres (LiDAR frame), remission. Rejects non-finite points."""
    points = np.frombuffer(_read_bytes(path, "scan", multiple=_SCAN_POINT_BYTES), np.float32).reshape(-1, 4)
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise ValueError(f"{path}: {int(bad.sum())} of {len(points)} points are not finite (first at row {int(np.argmax(bad))})")
    return points.copy()


def write_scan(path: str | os.PathLike, points: np.ndarray) -> Path:
    """Writes float32 (N, 4) points as ``velodyne/*.bin``."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"{path}: points must have shape (N, 4), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"{path}: refusing to write non-finite points")
    return write_atomic(path, np.ascontiguousarray(points, np.float32).tobytes())


def read_point_labels(path: str | os.PathLike, num_points: int | None = None) -> np.ndarray:
    """``labels/*.label`` -> uint32 (N,) raw labels; ``num_points`` (the scan's N) is checked when given."""
    expected = None if num_points is None else 4 * num_points
    return np.frombuffer(_read_bytes(path, "point label", expected=expected, multiple=4), np.uint32).copy()


def write_point_labels(path: str | os.PathLike, labels: np.ndarray) -> Path:
    """Writes uint32 (N,) raw labels (semantic | instance << 16) as ``labels/*.label``."""
    labels = np.asarray(labels)
    if labels.ndim != 1:
        raise ValueError(f"{path}: point labels must be 1-D, got shape {labels.shape}")
    if labels.size and (labels.min() < 0 or labels.max() > np.iinfo(np.uint32).max):
        raise ValueError(f"{path}: point labels must fit in uint32")
    return write_atomic(path, labels.astype(np.uint32).tobytes())


def split_point_labels(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint32 raw point labels -> (semantic uint16 = lower 16 bits, instance uint16 = upper 16 bits)."""
    raw = np.asarray(raw, np.uint32)
    return (raw & 0xFFFF).astype(np.uint16), (raw >> 16).astype(np.uint16)


def read_voxel_mask(path: str | os.PathLike) -> np.ndarray:
    """``voxels/*.bin|.invalid|.occluded`` -> bool (256, 256, 32)."""
    return unpack_bits(np.frombuffer(_read_bytes(path, "voxel mask", expected=MASK_BYTES), np.uint8))


def write_voxel_mask(path: str | os.PathLike, mask: np.ndarray) -> Path:
    """Writes a bool (256, 256, 32) mask, bit-packed MSB first."""
    mask = np.asarray(mask)
    _check_shape(mask, GRID_SHAPE, "voxel mask", path)
    return write_atomic(path, pack_bits(mask).tobytes())


def read_voxel_labels(path: str | os.PathLike) -> np.ndarray:
    """``voxels/*.label`` -> uint16 (256, 256, 32) raw ids."""
    data = _read_bytes(path, "voxel label", expected=VOXEL_LABEL_BYTES)
    return np.frombuffer(data, np.uint16).reshape(GRID_SHAPE).copy()


def write_voxel_labels(path: str | os.PathLike, labels: np.ndarray) -> Path:
    """Writes uint16 (256, 256, 32) raw ids as ``voxels/*.label`` (also used for predictions)."""
    labels = np.asarray(labels)
    _check_shape(labels, GRID_SHAPE, "voxel labels", path)
    if labels.size and (labels.min() < 0 or labels.max() > np.iinfo(np.uint16).max):
        raise ValueError(f"{path}: voxel labels must fit in uint16, got {labels.min()}..{labels.max()}")
    return write_atomic(path, labels.astype("<u2").tobytes())


# ----------------------------------------------------------------------------------------------------------------
# Multi-scale targets


def _block_histograms(label: np.ndarray, factor: int) -> np.ndarray:
    """int32 (X/f, Y/f, Z/f, 21) class counts of every f^3 block; bin 20 counts the 255s."""
    x, y, z = (n // factor for n in label.shape)
    blocks = label.reshape(x, factor, y, factor, z, factor).transpose(0, 2, 4, 1, 3, 5).reshape(-1, factor**3)
    code = np.where(blocks == IGNORE, NUM_CLASSES, blocks).astype(np.int64)
    code += np.arange(blocks.shape[0])[:, None] * (NUM_CLASSES + 1)
    counts = np.bincount(code.reshape(-1), minlength=blocks.shape[0] * (NUM_CLASSES + 1))
    return counts.astype(np.int32).reshape(x, y, z, NUM_CLASSES + 1)


def _majority(counts: np.ndarray, volume: int) -> np.ndarray:
    """Pooled labels from (..., 21) block histograms of ``volume`` voxels each."""
    # A block holds a real class unless its empty and ignored voxels fill it: cheaper than any() over 19 bins.
    has_class = counts[..., 0] + counts[..., NUM_CLASSES] < volume
    out = np.where(has_class, counts[..., 1:NUM_CLASSES].argmax(axis=-1) + 1, np.where(counts[..., 0] > 0, 0, IGNORE))
    return out.astype(np.uint8)


def label_pyramid(label: np.ndarray, factors: tuple[int, ...] = (2, 4, 8)) -> dict[int, np.ndarray]:
    """Occupied-biased majority pooling of a completion label at each factor.

    label: uint8 (X, Y, Z) with values 0..19 or 255 (ignore/invalid). factors: increasing, each dividing the next
    and every axis. Returns {f: uint8 (X/f, Y/f, Z/f)}: per f^3 block of the full-resolution label the most
    frequent class among 1..19 (ties -> the smallest id, as LMSCNet's np.unique + argmax), else 0 if any voxel
    is empty, else 255. Block histograms add, so coarser levels sum the finer level's counts.
    """
    label = np.asarray(label)
    chain = all(b % a == 0 for a, b in zip(factors, factors[1:])) and list(factors) == sorted(set(factors))
    if label.ndim != 3 or not factors or not chain or any(n % factors[-1] for n in label.shape):
        raise ValueError(f"label_pyramid: shape {label.shape} and factors {tuple(factors)} do not divide evenly")
    bad = (label > NUM_CLASSES - 1) & (label != IGNORE)
    if bad.any():
        raise ValueError(f"label_pyramid: values must be 0..{NUM_CLASSES - 1} or {IGNORE}, got {np.unique(label[bad])[:10]}")
    counts, previous, levels = _block_histograms(label, factors[0]), factors[0], {}
    for f in factors:
        if f > previous:
            r, (x, y, z, c) = f // previous, counts.shape
            counts = counts.reshape(x // r, r, y // r, r, z // r, r, c).sum(axis=(1, 3, 5))
        levels[f], previous = _majority(counts, f**3), f
    return levels


def downsample_labels(label: np.ndarray, factor: int) -> np.ndarray:
    """One level of :func:`label_pyramid`: uint8 (X/f, Y/f, Z/f) from a completion label (X, Y, Z)."""
    return label_pyramid(label, (factor,))[factor]


# ----------------------------------------------------------------------------------------------------------------
# Test-set submissions


class SubmissionError(ValueError):
    """A submission folder that the benchmark server would reject."""


def dataset_root(root: str | os.PathLike) -> Path:
    """The folder holding ``sequences/``: ``root`` itself or ``root/dataset`` (the layout of the official zips)."""
    root = Path(root)
    for candidate in (root, root / "dataset"):
        if (candidate / "sequences").is_dir():
            return candidate
    raise FileNotFoundError(f"{root}: no 'sequences' folder (nor 'dataset/sequences'); pass the SemanticKITTI root")


def sequence_dir(root: str | os.PathLike, sequence: int | str) -> Path:
    """``root/sequences/XX`` with a two-digit sequence number."""
    return Path(root) / "sequences" / f"{int(sequence):02d}"


def prediction_path(root: str | os.PathLike, sequence: int | str, frame: int | str) -> Path:
    """``root/sequences/XX/predictions/NNNNNN.label``."""
    return sequence_dir(root, sequence) / "predictions" / f"{int(frame):06d}.label"


def write_prediction(
    root: str | os.PathLike, sequence: int | str, frame: int | str, classes: np.ndarray, config: LabelConfig
) -> Path:
    """Writes predicted classes (256, 256, 32) in 0..19 as raw uint16 ids (learning_map_inv), atomically."""
    path = prediction_path(root, sequence, frame)
    classes = np.asarray(classes)
    _check_shape(classes, GRID_SHAPE, "predicted classes", path)
    return write_voxel_labels(path, config.to_raw(classes, source=str(path)))


def validate_submission(
    submission: str | os.PathLike, dataset: str | os.PathLike, config: LabelConfig, split: str = "test"
) -> int:
    """Checks a completion submission folder like semantic-kitti-api's validate_submission.py --task completion.

    For every sequence of ``split`` present in the dataset (all 11 in a full download) and every
    ``voxels/*.bin`` there must be
    ``sequences/XX/predictions/NNNNNN.label`` with exactly 256*256*32 uint16 entries, and nothing else but an
    optional top-level ``description.txt``. Returns the number of prediction files; raises SubmissionError.
    """
    submission, dataset, needed = Path(submission), dataset_root(dataset), set()
    sequences = [s for s in config.split[split] if (sequence_dir(dataset, s) / "voxels").is_dir()]
    if not sequences:
        raise SubmissionError(f"dataset {dataset}: none of the {split} sequences {config.split[split]} has a voxels folder")
    for seq in sequences:
        voxel_dir = sequence_dir(dataset, seq) / "voxels"
        pred_dir = sequence_dir(submission, seq) / "predictions"
        if not pred_dir.is_dir():
            raise SubmissionError(f'{submission}: directory "{pred_dir.relative_to(submission)}" missing')
        for voxel_file in sorted(voxel_dir.glob("*.bin")):
            size = voxel_file.stat().st_size
            if size != MASK_BYTES:
                raise SubmissionError(f"dataset {voxel_file}: expected {MASK_BYTES} bytes, got {size}")
            pred = prediction_path(submission, seq, voxel_file.stem)
            rel = pred.relative_to(submission)
            if not pred.is_file():
                raise SubmissionError(f'{submission}: "{rel}" is missing')
            if pred.stat().st_size != VOXEL_LABEL_BYTES:
                raise SubmissionError(
                    f'{submission}: label file "{rel}" should have {NUM_VOXELS} labels, '
                    f"but found {pred.stat().st_size / 2:g} labels"
                )
            needed.add(rel)
    present = {p.relative_to(submission) for p in submission.rglob("*") if p.is_file()} - {Path("description.txt")}
    extra = sorted(str(p) for p in present - needed)
    if extra:
        more = ", ..." if len(extra) > 10 else ""
        raise SubmissionError(f"{submission}: contains unneeded files, e.g. {', '.join(extra[:10])}{more}")
    return len(needed)
