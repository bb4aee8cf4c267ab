"""Synthetic SemanticKITTI: procedural street scenes seen by a simulated HDL-64E, written in the official layout.

A sequence is one straight street (road, sidewalks, terrain, parking, buildings, fences, parked cars, trees,
bushes, poles with signs, people) made of boxes, vertical cylinders and spheres (a
:class:`~omega_jax.geometry.primitives.Scene`), and a sensor driving along +x. Per scan, every beam is cast
against every primitive with :func:`omega_jax.geometry.raycast.scan`. Per voxel frame (every ``voxel_stride``-th
scan):

* ``voxels/*.bin``: the occupancy of the frame's own scan;
* ``voxels/*.label``: the complete scene (every voxel that intersects a primitive, solid inside), so occluded
  structure is in the target but not in the input;
* ``voxels/*.invalid``: voxels no sensor position of the sequence observes (neither seen through nor hit);
* ``voxels/*.occluded``: voxels not seen through from the frame's own position (its hit voxels included, as in
  the real data).

What a position observes is :func:`omega_jax.geometry.visibility.observe` (the scan's range image as a z-buffer:
a voxel is seen through when its centre is nearer than the return of the beam pointing at it). Poses are pure translations by multiples of the voxel size, so
each frame's grid is an exact window of one world grid per sequence. Deterministic for a seed.

CLI: ``python -m omega_jax.ssc.synth --out DIR --sequences 2 --frames 10``.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from omega_jax.geometry import primitives, raycast, visibility
from omega_jax.ssc import kitti
from omega_jax.ssc.data import KITTI_ORIGIN, VOXEL_SIZE, voxelize_points

__all__ = [
    "LABELLED_SEQUENCES",
    "PAINT_ORDER",
    "TEST_SEQUENCES",
    "LidarConfig",
    "SceneBuilder",
    "SynthConfig",
    "generate_sequence",
    "make_scene",
    "rasterize",
    "write_dataset",
]

# Sequences get the official numbers in this order, so that 2 sequences already give a train and a valid one.
LABELLED_SEQUENCES = (0, 8, 1, 2, 3, 4, 5, 6, 7, 9, 10)
TEST_SEQUENCES = tuple(range(11, 22))

ROAD, PARKING, SIDEWALK, BUILDING, FENCE, CAR, TRUCK = 40, 44, 48, 50, 51, 10, 18
VEGETATION, TRUNK, TERRAIN, POLE, SIGN, PERSON = 70, 71, 72, 80, 81, 30
# Typical remission of each raw class, so that intensity carries some signal as in real scans.
_REMISSION = {ROAD: 0.25, PARKING: 0.3, SIDEWALK: 0.35, BUILDING: 0.3, FENCE: 0.4, CAR: 0.15, TRUCK: 0.2,
              VEGETATION: 0.45, TRUNK: 0.35, TERRAIN: 0.5, POLE: 0.3, SIGN: 0.8, PERSON: 0.3}  # fmt: skip
_THINGS = (CAR, TRUCK, PERSON)
_FAR = 1.0e6  # where padding primitives sit: never hit within range
_CURB = 0.15  # sidewalk height above the road, metres


@dataclasses.dataclass(frozen=True)
class LidarConfig:
    """A spinning LiDAR like the Velodyne HDL-64E: its geometry (:meth:`sensor`), mounting height and noise."""

    beams: int = 64
    azimuths: int = 2048
    """columns per revolution (an HDL-64E at 10 Hz gives about 2000)"""
    fov_up: float = 2.0
    """degrees, elevation of the top beam"""
    fov_down: float = -24.8
    """degrees, elevation of the bottom beam"""
    max_range: float = 80.0
    """metres"""
    height: float = 1.73
    """metres above the road"""
    range_noise: float = 0.01
    """metres, standard deviation"""
    dropout: float = 0.02
    """fraction of returns lost"""

    def sensor(self) -> raycast.Lidar:
        """The beams as a :class:`~omega_jax.geometry.raycast.Lidar` at the sensor (no offset): rows from the top
        beam down, every beam cast against every primitive, about 4096 beams at a time."""
        sectors = max(1, min(self.azimuths, self.beams * self.azimuths // 4096))
        return raycast.Lidar(n_azimuth=self.azimuths, n_elevation=self.beams, elevation_deg=(self.fov_up, self.fov_down),
                             max_range=self.max_range, offset=(0.0, 0.0, 0.0), cull_k=None, sectors=sectors,
                             sector_k=None)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """A synthetic dataset."""

    sequences: int = 2
    """labelled sequences, numbered 00, 08, 01, 02, ... (train and valid splits)"""
    frames: int = 10
    """scans per sequence"""
    test_sequences: int = 0
    """unlabelled sequences 11, 12, ... (test split: scans and voxels/*.bin only)"""
    seed: int = 0
    voxel_stride: int = 5
    """voxel files for every N-th scan (the official data has N = 5)"""
    speed: float = 1.0
    """metres travelled per scan, a multiple of the 0.2 m voxel"""
    lidar: LidarConfig = LidarConfig()


# Rasterisation priority of each raw class: where primitives overlap, the larger paints over the smaller.
PAINT_ORDER = {ROAD: 0, TERRAIN: 0, SIDEWALK: 1, PARKING: 1, BUILDING: 3, FENCE: 4, VEGETATION: 5, CAR: 6, TRUCK: 6,
               TRUNK: 7, POLE: 8, SIGN: 9, PERSON: 10}  # fmt: skip
# SceneBuilder's kinds and the geometry kind each becomes (a sphere is a capsule of zero length, exactly).
_KIND = {"box": "box", "cylinder": "cylinder", "sphere": "capsule"}


class SceneBuilder:
    """Collects axis-aligned primitives and builds a :class:`~omega_jax.geometry.primitives.Scene` of them.

    Geometry per kind, metres: box (x0, y0, z0, x1, y1, z1); cylinder (cx, cy, r, z0, z1), vertical; sphere
    (cx, cy, cz, r). Each primitive's ``cls`` is the SemanticKITTI point label of its surface: the raw id in the
    low 16 bits, the instance id (things only, from 1) in the high 16 bits.
    """

    def __init__(self):
        self.parts = {"box": [], "cylinder": [], "sphere": []}
        self.next_instance = 1

    def add(self, kind: str, geometry, label: int) -> None:
        instance = 0
        if label in _THINGS:
            instance, self.next_instance = self.next_instance, self.next_instance + 1
        self.parts[kind].append((np.asarray(geometry, np.float64), label | instance << 16))

    def build(self) -> primitives.Scene:
        """The scene, each kind padded to a power of two (>= 16) with invalid primitives so that scenes share one
        compilation; rotations are the identity, the plane group is empty."""
        groups = {kind: _prims(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int32), 0) for kind in primitives.KINDS}
        for kind, rows in self.parts.items():
            g = np.array([r[0] for r in rows], np.float64).reshape(len(rows), -1)
            if kind == "box":
                pos, size = (g[:, :3] + g[:, 3:]) / 2, (g[:, 3:] - g[:, :3]) / 2
            elif kind == "cylinder":
                pos = np.stack([g[:, 0], g[:, 1], (g[:, 3] + g[:, 4]) / 2], -1)
                size = np.stack([g[:, 2], (g[:, 4] - g[:, 3]) / 2, np.zeros(len(g))], -1)
            else:
                pos, size = g[:, :3], np.stack([g[:, 3], np.zeros(len(g)), np.zeros(len(g))], -1)
            cls = np.array([r[1] for r in rows], np.int32)
            groups[_KIND[kind]] = _prims(pos, size, cls, max(16, 1 << int(np.ceil(np.log2(max(len(rows), 1))))))
        return primitives.Scene(**groups)


def _prims(pos: np.ndarray, size: np.ndarray, cls: np.ndarray, count: int) -> primitives.Prims:
    """Axis-aligned primitives padded to ``count`` with invalid ones far away."""
    pad = count - len(pos)
    return primitives.Prims(
        pos=jnp.asarray(np.concatenate([pos, np.full((pad, 3), _FAR)]), jnp.float32),
        rot=jnp.asarray(np.broadcast_to(np.eye(3), (count, 3, 3)), jnp.float32),
        size=jnp.asarray(np.concatenate([size, np.zeros((pad, 3))]), jnp.float32),
        cls=jnp.asarray(np.concatenate([cls, np.zeros(pad, np.int32)]), jnp.int32),
        valid=jnp.asarray(np.arange(count) < len(pos)),
    )


def make_scene(rng: np.random.Generator, length: float, ground: float) -> primitives.Scene:
    """A random street along +x over x in [-10, length + 10] m; ``ground`` is the road height in metres."""
    b, x_lo, x_hi = SceneBuilder(), -10.0, length + 10.0
    half_road = rng.uniform(3.0, 4.5)
    walk = rng.uniform(2.0, 3.5)
    b.add("box", (x_lo, -half_road, ground - 0.4, x_hi, half_road, ground), ROAD)
    for side in (-1.0, 1.0):
        inner, outer = half_road, half_road + walk
        y0, y1 = sorted((side * inner, side * outer))
        b.add("box", (x_lo, y0, ground - 0.4, x_hi, y1, ground + _CURB), SIDEWALK)
        y0, y1 = sorted((side * outer, side * 40.0))
        b.add("box", (x_lo, y0, ground - 0.4, x_hi, y1, ground + 0.05), TERRAIN)
        x = x_lo + rng.uniform(0, 10)
        while x < x_hi:  # a parking bay now and then, on the terrain next to the sidewalk
            if rng.random() < 0.3:
                lo, hi = sorted((side * outer, side * (outer + 5.0)))
                b.add("box", (x, lo, ground - 0.4, x + rng.uniform(6, 14), hi, ground + 0.06), PARKING)
            x += rng.uniform(15, 30)
        _street_side(b, rng, side, half_road, outer, ground, x_lo, x_hi)
    return b.build()


def _street_side(b: SceneBuilder, rng, side, half_road, outer, ground, x_lo, x_hi) -> None:
    """Buildings with fenced gaps, parked cars, trees, bushes, poles with signs and people on one side."""
    setback = outer + rng.uniform(3.0, 8.0)
    x = x_lo
    while x < x_hi:
        length, depth, height = rng.uniform(6, 20), rng.uniform(6, 12), rng.uniform(3.5, 12)
        y0, y1 = sorted((side * setback, side * (setback + depth)))
        b.add("box", (x, y0, ground, x + length, y1, ground + height), BUILDING)
        x += length
        gap = rng.uniform(2, 9)
        if rng.random() < 0.6:
            fy = side * (setback - rng.uniform(0.5, 1.5))
            b.add("box", (x, min(fy, fy + side * 0.1), ground, x + gap, max(fy, fy + side * 0.1),
                          ground + rng.uniform(1.0, 1.8)), FENCE)  # fmt: skip
        x += gap
    x = x_lo + rng.uniform(0, 6)
    while x < x_hi:  # parked vehicles along the kerb
        truck = rng.random() < 0.15
        length, width, height = (rng.uniform(6, 9), 2.4, rng.uniform(2.6, 3.4)) if truck else (
            rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6))  # fmt: skip
        yc = side * (half_road - width / 2 - rng.uniform(0.1, 0.4))
        b.add("box", (x, yc - width / 2, ground + 0.15, x + length, yc + width / 2, ground + height),
              TRUCK if truck else CAR)  # fmt: skip
        x += length + rng.uniform(1.0, 12.0)
    x = x_lo + rng.uniform(0, 8)
    while x < x_hi:  # trees on the outer edge of the sidewalk, poles and bushes between them
        yt = side * (outer - rng.uniform(0.4, 1.0))
        trunk_h, crown = rng.uniform(1.8, 3.5), rng.uniform(1.3, 2.8)
        b.add("cylinder", (x, yt, rng.uniform(0.12, 0.3), ground + _CURB, ground + trunk_h + crown), TRUNK)
        b.add("sphere", (x, yt, ground + trunk_h + crown, crown), VEGETATION)
        if rng.random() < 0.5:
            xp, yp = x + rng.uniform(3, 6), side * (half_road + rng.uniform(0.3, 0.8))
            pole_h = rng.uniform(3.5, 7.0)
            b.add("cylinder", (xp, yp, 0.08, ground + _CURB, ground + pole_h), POLE)
            if rng.random() < 0.6:
                b.add("box", (xp - 0.05, yp - 0.35, ground + pole_h - 0.9, xp + 0.05, yp + 0.35, ground + pole_h - 0.2),
                      SIGN)  # fmt: skip
        if rng.random() < 0.5:
            xb, yb = x + rng.uniform(1, 8), side * (outer + rng.uniform(0.5, 4.0))
            size = rng.uniform(0.8, 2.5, size=3)
            b.add("box", (xb, yb - size[1] / 2, ground, xb + size[0], yb + size[1] / 2, ground + size[2] * 0.6),
                  VEGETATION)  # fmt: skip
        x += rng.uniform(6, 14)
    for _ in range(rng.poisson(0.08 * (x_hi - x_lo))):  # pedestrians on the sidewalk
        xp, yp = rng.uniform(x_lo, x_hi), side * rng.uniform(half_road + 0.4, outer - 0.4)
        b.add("box", (xp - 0.25, yp - 0.25, ground + 0.15, xp + 0.25, yp + 0.25, ground + 0.15 + rng.uniform(1.5, 1.9)),
              PERSON)  # fmt: skip


def rasterize(scene: primitives.Scene, origin: np.ndarray, shape: tuple[int, int, int], voxel_size: float) -> np.ndarray:
    """uint16 ``shape`` raw labels of every voxel that intersects a primitive (closed sets), 0 elsewhere.

    ``scene`` as :class:`SceneBuilder` makes it (axis-aligned boxes, vertical cylinders, spheres as capsules of
    zero length). Exact voxel/primitive intersection, so each surface point lies in a labelled voxel; where
    primitives overlap, the higher :data:`PAINT_ORDER` paints over the lower. origin (3,) metres is the grid's
    lower corner.
    """
    grid = np.zeros(shape, np.uint16)
    origin = np.asarray(origin, np.float64)
    items = []
    for kind in ("box", "cylinder", "capsule"):
        prims = getattr(scene, kind)
        pos, size = np.asarray(prims.pos, np.float64), np.asarray(prims.size, np.float64)
        labels = np.asarray(prims.cls) & 0xFFFF
        if kind == "capsule" and (size[:, 1] != 0).any():
            raise ValueError("rasterize takes spheres (capsules of zero length) only")
        items += [(kind, p, sz, int(lab)) for p, sz, lab, ok in zip(pos, size, labels, np.asarray(prims.valid)) if ok]
    for kind, pos, size, label in sorted(items, key=lambda item: PAINT_ORDER[item[3]]):
        r = size[0]
        if kind == "box":
            lo, hi = pos - size, pos + size
        elif kind == "cylinder":
            lo, hi = pos - [r, r, size[1]], pos + [r, r, size[1]]
        else:
            lo, hi = pos - r, pos + r
        first = np.maximum(np.floor((lo - origin) / voxel_size).astype(int), 0)
        last = np.minimum(np.floor((hi - origin) / voxel_size).astype(int), np.asarray(shape) - 1)
        if (last < first).any():
            continue
        block = tuple(slice(f, l + 1) for f, l in zip(first, last))
        if kind == "box":
            grid[block] = label
            continue
        # Lower corners of the block's voxels per axis, for the closest-point-in-voxel test.
        corner = [origin[a] + np.arange(first[a], last[a] + 1) * voxel_size for a in range(3)]
        near = [np.clip(v, c0, c0 + voxel_size) for v, c0 in zip(pos, corner)]
        if kind == "cylinder":
            dist2 = (near[0] - pos[0])[:, None] ** 2 + (near[1] - pos[1])[None, :] ** 2
            inside = np.broadcast_to((dist2 <= r * r)[:, :, None], grid[block].shape)
        else:
            dist2 = ((near[0] - pos[0])[:, None, None] ** 2 + (near[1] - pos[1])[None, :, None] ** 2
                     + (near[2] - pos[2])[None, None, :] ** 2)  # fmt: skip
            inside = dist2 <= r * r
        grid[block] = np.where(inside, label, grid[block])
    return grid


_cast = jax.jit(raycast.scan, static_argnums=0)


def _scan(scene: primitives.Scene, sensor, lidar: LidarConfig, rng: np.random.Generator):
    """One scan from ``sensor`` (world metres): points (N, 4) in the sensor frame, SemanticKITTI point labels (N,)
    uint32, and the range of every beam of ``lidar.sensor()`` (R,) float32 m, inf where no return came back."""
    cloud = _cast(lidar.sensor(), scene, jnp.asarray(sensor, jnp.float32), jnp.eye(3))
    t, cls, dirs = np.asarray(cloud.dist), np.asarray(cloud.cls), lidar.sensor().directions().astype(np.float32)
    keep = np.isfinite(t) & (rng.random(t.shape) >= lidar.dropout)
    t = np.where(keep, t + rng.normal(0.0, lidar.range_noise, t.shape).astype(np.float32), np.inf).astype(np.float32)
    point_labels = cls[keep].astype(np.uint32)
    raw = point_labels & 0xFFFF
    remission = np.vectorize(_REMISSION.get, otypes=[np.float32])(raw) if raw.size else np.zeros(0, np.float32)
    remission = np.clip(remission + rng.normal(0.0, 0.05, raw.shape), 0.0, 1.0)
    points = np.concatenate([dirs[keep] * t[keep, None], remission[:, None]], axis=1).astype(np.float32)
    return points, point_labels, t


def _fill_from_points(label: np.ndarray, points: np.ndarray, raw: np.ndarray, origin, voxel_size: float) -> None:
    """Gives every empty voxel that holds scan points the largest raw id among them (in place).

    Range noise can push a return just past a surface into a voxel the primitive does not touch; this keeps the
    scan's occupancy inside the label's, as the real labels (voxelized accumulated scans) are.
    """
    idx = np.floor((points[:, :3] - np.asarray(origin)) / voxel_size).astype(np.int64)
    inside = ((idx >= 0) & (idx < np.asarray(label.shape))).all(axis=1)
    flat = np.ravel_multi_index(tuple(idx[inside].T), label.shape)
    best = np.zeros(label.size, np.int64)
    np.maximum.at(best, flat, raw[inside].astype(np.int64))
    view = label.reshape(-1)
    view[:] = np.where((view == 0) & (best > 0), best, view)


def generate_sequence(config: SynthConfig, sequence: int, labelled: bool, out: Path) -> None:
    """Writes one sequence's files under ``out`` (``velodyne/``, ``labels/``, ``voxels/``, poses, calib, times)."""
    lidar, vs = config.lidar, VOXEL_SIZE
    step = round(config.speed / vs)
    if abs(step * vs - config.speed) > 1e-9 or step < 0:
        raise ValueError(f"speed {config.speed} m must be a non-negative multiple of the voxel size {vs} m")
    rng = np.random.default_rng([config.seed, sequence])
    scene = make_scene(rng, length=config.speed * (config.frames - 1) + 51.2, ground=-lidar.height)
    origin = np.asarray(KITTI_ORIGIN)
    shape = kitti.GRID_SHAPE
    world_shape = (step * (config.frames - 1) + shape[0], shape[1], shape[2])
    world_label = rasterize(scene, origin, world_shape, vs) if labelled else None
    observed = np.zeros(world_shape, bool)
    # Each scan is observed over the part of the world grid within its range along x, the sensor at its centre.
    reach = int(np.ceil(lidar.max_range / vs))
    window = min(world_shape[0], 2 * reach + 1)
    own = {}
    for k in range(config.frames):
        sensor = np.array([k * config.speed, 0.0, 0.0])
        points, point_labels, dist = _scan(scene, sensor, lidar, np.random.default_rng([config.seed, sequence, k]))
        kitti.write_scan(out / "velodyne" / f"{k:06d}.bin", points)
        if not labelled:
            if k % config.voxel_stride == 0:
                kitti.write_voxel_mask(out / "voxels" / f"{k:06d}.bin", voxelize_points(points))
            continue
        kitti.write_point_labels(out / "labels" / f"{k:06d}.label", point_labels)
        start = int(np.clip(k * step - reach, 0, world_shape[0] - window))
        part_origin = origin + np.array([start * vs, 0.0, 0.0])
        free, hit = (np.asarray(a) for a in visibility.observe(
            lidar.sensor(), jnp.asarray(dist), jnp.asarray(sensor, jnp.float32), jnp.eye(3),
            jnp.asarray(part_origin, jnp.float32), (window,) + shape[1:], vs))  # fmt: skip
        observed[start : start + window] |= free | hit
        if k % config.voxel_stride == 0:
            occupancy = voxelize_points(points)
            free = free[k * step - start : k * step - start + shape[0]]
            own[k] = (points, point_labels & 0xFFFF, occupancy, free)
    if labelled:
        for k, (points, raw, occupancy, free) in own.items():
            label = world_label[k * step : k * step + shape[0]].copy()
            _fill_from_points(label, points, raw, origin, vs)
            stem = out / "voxels" / f"{k:06d}"
            kitti.write_voxel_mask(stem.with_suffix(".bin"), occupancy)
            kitti.write_voxel_labels(stem.with_suffix(".label"), label)
            kitti.write_voxel_mask(stem.with_suffix(".invalid"), ~observed[k * step : k * step + shape[0]])
            kitti.write_voxel_mask(stem.with_suffix(".occluded"), ~free | occupancy)
    poses = "".join(f"1 0 0 {k * config.speed:.6e} 0 1 0 0 0 0 1 0\n" for k in range(config.frames))
    kitti.write_atomic(out / "poses.txt", poses.encode())
    kitti.write_atomic(out / "times.txt", "".join(f"{0.1 * k:.6e}\n" for k in range(config.frames)).encode())
    camera = "7.0e+02 0 6.0e+02 0 0 7.0e+02 1.8e+02 0 0 0 1 0"
    calib = "".join(f"P{i}: {camera}\n" for i in range(4)) + "Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n"
    kitti.write_atomic(out / "calib.txt", calib.encode())


def write_dataset(out: str | os.PathLike, config: SynthConfig = SynthConfig(), overwrite: bool = False) -> list[Path]:
    """Writes ``out/sequences/XX`` for every sequence of ``config``; returns their folders.

    Each sequence is built in a hidden sibling folder and renamed into place when complete, so an interrupted
    run leaves no half-written sequence. Existing sequences are an error unless ``overwrite``.
    """
    if config.sequences > len(LABELLED_SEQUENCES) or config.test_sequences > len(TEST_SEQUENCES):
        raise ValueError(f"at most {len(LABELLED_SEQUENCES)} labelled and {len(TEST_SEQUENCES)} test sequences")
    if config.frames < 1 or config.voxel_stride < 1:
        raise ValueError(f"frames and voxel_stride must be >= 1, got {config.frames}, {config.voxel_stride}")
    jobs = [(s, True) for s in LABELLED_SEQUENCES[: config.sequences]]
    jobs += [(s, False) for s in TEST_SEQUENCES[: config.test_sequences]]
    targets = [kitti.sequence_dir(out, s) for s, _ in jobs]
    existing = [str(t) for t in targets if t.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{', '.join(existing)} already exist; pass overwrite=True (--overwrite) to replace them")
    for (sequence, labelled), target in zip(jobs, targets):
        partial = target.with_name(f".{target.name}.partial")
        shutil.rmtree(partial, ignore_errors=True)
        generate_sequence(config, sequence, labelled, partial)
        if target.exists():
            shutil.rmtree(target)
        os.replace(partial, target)
    return targets


@dataclasses.dataclass(frozen=True)
class Args:
    """Write a synthetic SemanticKITTI dataset in the official layout."""

    out: Path
    """dataset root; sequences go to OUT/sequences/XX"""
    config: SynthConfig = SynthConfig()
    overwrite: bool = False
    """replace sequences that already exist"""


def main(args: Args) -> None:
    start = time.perf_counter()
    targets = write_dataset(args.out, args.config, overwrite=args.overwrite)
    print(f"wrote {len(targets)} sequences x {args.config.frames} scans to {args.out} in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main(tyro.cli(Args, config=(tyro.conf.OmitArgPrefixes,)))
