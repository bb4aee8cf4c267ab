"""Synthetic SemanticKITTI: procedural street scenes seen by a simulated HDL-64E, written in the official layout.

A sequence is one straight street (road, sidewalks, terrain, parking, buildings, fences, parked cars, trees,
bushes, poles with signs, people) made of boxes, vertical cylinders and spheres, and a sensor driving along +x.
Per scan, every beam is ray-cast against every primitive in JAX (vectorised over rays and primitives). Per voxel
frame (every ``voxel_stride``-th scan):

* ``voxels/*.bin``: the occupancy of the frame's own scan;
* ``voxels/*.label``: the complete scene (every voxel that intersects a primitive, solid inside), so occluded
  structure is in the target but not in the input;
* ``voxels/*.invalid``: voxels no sensor position of the sequence observes (neither seen through nor hit);
* ``voxels/*.occluded``: voxels not seen through from the frame's own position (its hit voxels included, as in
  the real data).

Visibility uses the scan's range image as a z-buffer: a voxel is seen through from a position when its centre is
nearer than the return of the beam pointing at it. Poses are pure translations by multiples of the voxel size, so
each frame's grid is an exact window of one world grid per sequence. Deterministic for a seed.

CLI: ``python -m omega_jax.ssc.synth --out DIR --sequences 2 --frames 10``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from omega_jax.ssc import kitti
from omega_jax.ssc.data import KITTI_ORIGIN, VOXEL_SIZE, voxelize_points

__all__ = [
    "LidarConfig",
    "SynthConfig",
    "Scene",
    "SceneBuilder",
    "make_scene",
    "pack_scene",
    "ray_directions",
    "cast_rays",
    "seen_through",
    "rasterize",
    "generate_sequence",
    "write_dataset",
    "LABELLED_SEQUENCES",
    "TEST_SEQUENCES",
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
    """A spinning LiDAR like the Velodyne HDL-64E."""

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


@dataclasses.dataclass(frozen=True)
class Scene:
    """Primitives in the world frame (metres; ground at z = -lidar height). Labels are raw SemanticKITTI ids.

    boxes (Nb, 6): x0, y0, z0, x1, y1, z1; cylinders (Nc, 5): cx, cy, r, z0, z1 (vertical); spheres (Ns, 4):
    cx, cy, cz, r. ``*_label`` / ``*_instance`` int32 per primitive; ``*_order`` int32 rasterisation priority
    (larger paints over smaller where primitives overlap).
    """

    boxes: np.ndarray
    box_label: np.ndarray
    box_instance: np.ndarray
    box_order: np.ndarray
    cylinders: np.ndarray
    cylinder_label: np.ndarray
    cylinder_instance: np.ndarray
    cylinder_order: np.ndarray
    spheres: np.ndarray
    sphere_label: np.ndarray
    sphere_instance: np.ndarray
    sphere_order: np.ndarray


class SceneBuilder:
    """Collects primitives with their label, instance id and paint order."""

    def __init__(self):
        self.parts = {"box": [], "cylinder": [], "sphere": []}
        self.next_instance = 1

    def add(self, kind: str, geometry, label: int, order: int) -> None:
        instance = 0
        if label in _THINGS:
            instance, self.next_instance = self.next_instance, self.next_instance + 1
        self.parts[kind].append((np.asarray(geometry, np.float32), label, instance, order))

    def build(self) -> Scene:
        fields = {}
        for kind, plural, width in (("box", "boxes", 6), ("cylinder", "cylinders", 5), ("sphere", "spheres", 4)):
            rows = self.parts[kind]
            fields[plural] = np.array([r[0] for r in rows], np.float32).reshape(-1, width)
            for i, name in enumerate(("label", "instance", "order"), start=1):
                fields[f"{kind}_{name}"] = np.array([r[i] for r in rows], np.int32)
        return Scene(**fields)


def make_scene(rng: np.random.Generator, length: float, ground: float) -> Scene:
    """A random street along +x over x in [-10, length + 10] m; ``ground`` is the road height in metres."""
    b, x_lo, x_hi = SceneBuilder(), -10.0, length + 10.0
    half_road = rng.uniform(3.0, 4.5)
    walk = rng.uniform(2.0, 3.5)
    b.add("box", (x_lo, -half_road, ground - 0.4, x_hi, half_road, ground), ROAD, 0)
    for side in (-1.0, 1.0):
        inner, outer = half_road, half_road + walk
        y0, y1 = sorted((side * inner, side * outer))
        b.add("box", (x_lo, y0, ground - 0.4, x_hi, y1, ground + _CURB), SIDEWALK, 1)
        y0, y1 = sorted((side * outer, side * 40.0))
        b.add("box", (x_lo, y0, ground - 0.4, x_hi, y1, ground + 0.05), TERRAIN, 0)
        x = x_lo + rng.uniform(0, 10)
        while x < x_hi:  # a parking bay now and then, on the terrain next to the sidewalk
            if rng.random() < 0.3:
                lo, hi = sorted((side * outer, side * (outer + 5.0)))
                b.add("box", (x, lo, ground - 0.4, x + rng.uniform(6, 14), hi, ground + 0.06), PARKING, 1)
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
        b.add("box", (x, y0, ground, x + length, y1, ground + height), BUILDING, 3)
        x += length
        gap = rng.uniform(2, 9)
        if rng.random() < 0.6:
            fy = side * (setback - rng.uniform(0.5, 1.5))
            b.add("box", (x, min(fy, fy + side * 0.1), ground, x + gap, max(fy, fy + side * 0.1),
                          ground + rng.uniform(1.0, 1.8)), FENCE, 4)  # fmt: skip
        x += gap
    x = x_lo + rng.uniform(0, 6)
    while x < x_hi:  # parked vehicles along the kerb
        truck = rng.random() < 0.15
        length, width, height = (rng.uniform(6, 9), 2.4, rng.uniform(2.6, 3.4)) if truck else (
            rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6))  # fmt: skip
        yc = side * (half_road - width / 2 - rng.uniform(0.1, 0.4))
        b.add("box", (x, yc - width / 2, ground + 0.15, x + length, yc + width / 2, ground + height),
              TRUCK if truck else CAR, 6)  # fmt: skip
        x += length + rng.uniform(1.0, 12.0)
    x = x_lo + rng.uniform(0, 8)
    while x < x_hi:  # trees on the outer edge of the sidewalk, poles and bushes between them
        yt = side * (outer - rng.uniform(0.4, 1.0))
        trunk_h, crown = rng.uniform(1.8, 3.5), rng.uniform(1.3, 2.8)
        b.add("cylinder", (x, yt, rng.uniform(0.12, 0.3), ground + _CURB, ground + trunk_h + crown), TRUNK, 7)
        b.add("sphere", (x, yt, ground + trunk_h + crown, crown), VEGETATION, 5)
        if rng.random() < 0.5:
            xp, yp = x + rng.uniform(3, 6), side * (half_road + rng.uniform(0.3, 0.8))
            pole_h = rng.uniform(3.5, 7.0)
            b.add("cylinder", (xp, yp, 0.08, ground + _CURB, ground + pole_h), POLE, 8)
            if rng.random() < 0.6:
                b.add("box", (xp - 0.05, yp - 0.35, ground + pole_h - 0.9, xp + 0.05, yp + 0.35, ground + pole_h - 0.2),
                      SIGN, 9)  # fmt: skip
        if rng.random() < 0.5:
            xb, yb = x + rng.uniform(1, 8), side * (outer + rng.uniform(0.5, 4.0))
            size = rng.uniform(0.8, 2.5, size=3)
            b.add("box", (xb, yb - size[1] / 2, ground, xb + size[0], yb + size[1] / 2, ground + size[2] * 0.6),
                  VEGETATION, 5)  # fmt: skip
        x += rng.uniform(6, 14)
    for _ in range(rng.poisson(0.08 * (x_hi - x_lo))):  # pedestrians on the sidewalk
        xp, yp = rng.uniform(x_lo, x_hi), side * rng.uniform(half_road + 0.4, outer - 0.4)
        b.add("box", (xp - 0.25, yp - 0.25, ground + 0.15, xp + 0.25, yp + 0.25, ground + 0.15 + rng.uniform(1.5, 1.9)),
              PERSON, 10)  # fmt: skip


def ray_directions(lidar: LidarConfig) -> np.ndarray:
    """float32 (beams * azimuths, 3) unit directions, beam-major: elevation fov_up..fov_down, azimuth 0..2pi."""
    elev = np.deg2rad(np.linspace(lidar.fov_up, lidar.fov_down, lidar.beams))[:, None]
    az = (2 * np.pi * np.arange(lidar.azimuths) / lidar.azimuths)[None, :]
    dirs = np.stack(np.broadcast_arrays(np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)), -1)
    return dirs.reshape(-1, 3).astype(np.float32)


def _pad(rows: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """Pads primitives to a power of two (>= 16) with never-hit ones, so scenes share one compilation."""
    size = max(16, 1 << int(np.ceil(np.log2(max(len(rows), 1)))))
    return np.concatenate([rows, np.broadcast_to(fill, (size - len(rows), rows.shape[1]))]).astype(np.float32)


def _hit_boxes(o, d, boxes):
    inv = 1.0 / jnp.where(jnp.abs(d) < 1e-9, 1e-9, d)
    t1 = (boxes[None, :, :3] - o) * inv[:, None, :]
    t2 = (boxes[None, :, 3:] - o) * inv[:, None, :]
    near = jnp.minimum(t1, t2).max(-1)
    far = jnp.maximum(t1, t2).min(-1)
    return jnp.where((near <= far) & (near > 1e-3), near, jnp.inf)


def _hit_cylinders(o, d, cyl):
    cx, cy, r, z0, z1 = (cyl[None, :, i] for i in range(5))
    ox, oy = o[0] - cx, o[1] - cy
    dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    a = dx * dx + dy * dy
    half_b = dx * ox + dy * oy
    disc = half_b * half_b - a * (ox * ox + oy * oy - r * r)
    side = (-half_b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.where(a > 1e-12, a, 1e-12)
    z = o[2] + side * dz
    side = jnp.where((disc >= 0) & (a > 1e-12) & (side > 1e-3) & (z >= z0) & (z <= z1), side, jnp.inf)
    cap = (z1 - o[2]) / jnp.where(jnp.abs(dz) < 1e-9, 1e-9, dz)
    in_cap = (ox + cap * dx) ** 2 + (oy + cap * dy) ** 2 <= r * r
    return jnp.minimum(side, jnp.where(in_cap & (cap > 1e-3), cap, jnp.inf))


def _hit_spheres(o, d, sph):
    oc = o - sph[:, :3]
    half_b = d @ oc.T
    disc = half_b * half_b - ((oc * oc).sum(-1) - sph[:, 3] ** 2)[None, :]
    t = -half_b - jnp.sqrt(jnp.maximum(disc, 0.0))
    return jnp.where((disc >= 0) & (t > 1e-3), t, jnp.inf)


@functools.partial(jax.jit, static_argnames=("max_range", "chunk"))
def cast_rays(origin, dirs, boxes, cylinders, spheres, max_range: float, chunk: int = 4096):
    """Nearest hit of every ray: origin (3,), dirs (R, 3) unit, primitives as in :class:`Scene` (padded).

    Returns t float32 (R,) metres (inf for no hit within max_range) and index int32 (R,) of the hit primitive
    in the concatenation boxes + cylinders + spheres (-1 for none). R must be a multiple of ``chunk``.
    """

    def one_chunk(d):
        t = jnp.concatenate([_hit_boxes(origin, d, boxes), _hit_cylinders(origin, d, cylinders),
                             _hit_spheres(origin, d, spheres)], axis=1)  # fmt: skip
        index = jnp.argmin(t, axis=1)
        best = jnp.take_along_axis(t, index[:, None], axis=1)[:, 0]
        hit = best <= max_range
        return jnp.where(hit, best, jnp.inf), jnp.where(hit, index, -1).astype(jnp.int32)

    t, index = jax.lax.map(one_chunk, dirs.reshape(-1, chunk, 3))
    return t.reshape(-1), index.reshape(-1)


@functools.partial(jax.jit, static_argnames=("shape", "voxel_size", "lidar"))
def seen_through(sensor, range_image, grid_origin, shape: tuple, voxel_size: float, lidar: LidarConfig):
    """bool ``shape``: voxels whose centre is nearer than the return of the beam that points at it.

    sensor (3,) and grid_origin (3,) in metres; range_image float32 (beams, azimuths), metres, 0 where the beam
    gave no return (no return carries no free-space information, as with a real sensor).
    """
    axes = [grid_origin[i] + (jnp.arange(shape[i]) + 0.5) * voxel_size - sensor[i] for i in range(3)]
    x, y, z = axes[0][:, None, None], axes[1][None, :, None], axes[2][None, None, :]
    horizontal = jnp.sqrt(x * x + y * y)
    distance = jnp.sqrt(horizontal * horizontal + z * z)
    step_el = (lidar.fov_up - lidar.fov_down) / (lidar.beams - 1)
    row = jnp.round((lidar.fov_up - jnp.degrees(jnp.arctan2(z, horizontal))) / step_el).astype(jnp.int32)
    col = jnp.round(jnp.arctan2(y, x) % (2 * jnp.pi) / (2 * jnp.pi) * lidar.azimuths).astype(jnp.int32) % lidar.azimuths
    in_fov = (row >= 0) & (row < lidar.beams)
    depth = range_image[jnp.clip(row, 0, lidar.beams - 1), col]
    return in_fov & (distance + 0.5 * voxel_size < depth)


def rasterize(scene: Scene, origin: np.ndarray, shape: tuple[int, int, int], voxel_size: float) -> np.ndarray:
    """uint16 ``shape`` raw labels of every voxel that intersects a primitive (closed sets), 0 elsewhere.

    Exact voxel/primitive intersection, so each surface point lies in a labelled voxel; higher ``*_order`` paints
    over lower. origin (3,) metres is the grid's lower corner.
    """
    grid = np.zeros(shape, np.uint16)
    origin = np.asarray(origin, np.float64)
    items = [("box", i, o) for i, o in enumerate(scene.box_order)]
    items += [("cylinder", i, o) for i, o in enumerate(scene.cylinder_order)]
    items += [("sphere", i, o) for i, o in enumerate(scene.sphere_order)]
    for kind, i, _ in sorted(items, key=lambda item: item[2]):
        if kind == "box":
            lo, hi = scene.boxes[i, :3], scene.boxes[i, 3:]
            label = scene.box_label[i]
        elif kind == "cylinder":
            cx, cy, r, z0, z1 = scene.cylinders[i]
            lo, hi = np.array([cx - r, cy - r, z0]), np.array([cx + r, cy + r, z1])
            label = scene.cylinder_label[i]
        else:
            c, r = scene.spheres[i, :3], scene.spheres[i, 3]
            lo, hi = c - r, c + r
            label = scene.sphere_label[i]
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
        near = [np.clip(v, c0, c0 + voxel_size) for v, c0 in zip(
            (cx, cy) if kind == "cylinder" else c, corner)]  # fmt: skip
        if kind == "cylinder":
            dist2 = (near[0] - cx)[:, None] ** 2 + (near[1] - cy)[None, :] ** 2
            inside = np.broadcast_to((dist2 <= r * r)[:, :, None], grid[block].shape)
        else:
            dist2 = ((near[0] - c[0])[:, None, None] ** 2 + (near[1] - c[1])[None, :, None] ** 2
                     + (near[2] - c[2])[None, None, :] ** 2)  # fmt: skip
            inside = dist2 <= r * r
        grid[block] = np.where(inside, label, grid[block])
    return grid


def _scan(scene_arrays, labels, instances, dirs, sensor, lidar: LidarConfig, rng: np.random.Generator):
    """One scan from ``sensor`` (world metres): points (N, 4) in the sensor frame, raw labels (N,) uint32,
    and the range image (beams, azimuths) with 0 where no return came back."""
    t, index = (np.asarray(a) for a in cast_rays(jnp.asarray(sensor, jnp.float32), dirs, *scene_arrays,
                                                 max_range=lidar.max_range))  # fmt: skip
    keep = np.isfinite(t) & (rng.random(t.shape) >= lidar.dropout)
    t = np.where(keep, t + rng.normal(0.0, lidar.range_noise, t.shape).astype(np.float32), 0.0)
    raw = labels[index[keep]]
    remission = np.vectorize(_REMISSION.get, otypes=[np.float32])(raw) if raw.size else np.zeros(0, np.float32)
    remission = np.clip(remission + rng.normal(0.0, 0.05, raw.shape), 0.0, 1.0)
    points = np.concatenate([np.asarray(dirs)[keep] * t[keep, None], remission[:, None]], axis=1).astype(np.float32)
    point_labels = raw.astype(np.uint32) | (instances[index[keep]].astype(np.uint32) << 16)
    return points, point_labels, t.reshape(lidar.beams, lidar.azimuths).astype(np.float32)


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


def pack_scene(scene: Scene) -> tuple[tuple[jax.Array, ...], np.ndarray, np.ndarray]:
    """Padded device arrays (boxes, cylinders, spheres) for :func:`cast_rays`, and the raw label and instance id
    of each padded primitive in cast_rays' index order."""
    kinds = [
        (scene.boxes, [_FAR] * 6, scene.box_label, scene.box_instance),
        (scene.cylinders, [_FAR, _FAR, 0.0, 1.0, 0.0], scene.cylinder_label, scene.cylinder_instance),
        (scene.spheres, [_FAR, _FAR, _FAR, 0.0], scene.sphere_label, scene.sphere_instance),
    ]
    arrays, labels, instances = [], [], []
    for rows, fill, label, instance in kinds:
        padded = _pad(rows, np.array(fill))
        arrays.append(jnp.asarray(padded))
        pad = np.zeros(len(padded) - len(rows), np.int32)
        labels.append(np.concatenate([label, pad]))
        instances.append(np.concatenate([instance, pad]))
    return tuple(arrays), np.concatenate(labels), np.concatenate(instances)


def generate_sequence(config: SynthConfig, sequence: int, labelled: bool, out: Path) -> None:
    """Writes one sequence's files under ``out`` (``velodyne/``, ``labels/``, ``voxels/``, poses, calib, times)."""
    lidar, vs = config.lidar, VOXEL_SIZE
    step = round(config.speed / vs)
    if abs(step * vs - config.speed) > 1e-9 or step < 0:
        raise ValueError(f"speed {config.speed} m must be a non-negative multiple of the voxel size {vs} m")
    rng = np.random.default_rng([config.seed, sequence])
    scene = make_scene(rng, length=config.speed * (config.frames - 1) + 51.2, ground=-lidar.height)
    scene_arrays, labels, instances = pack_scene(scene)
    dirs = jnp.asarray(ray_directions(lidar))
    origin = np.asarray(KITTI_ORIGIN)
    shape = kitti.GRID_SHAPE
    world_shape = (step * (config.frames - 1) + shape[0], shape[1], shape[2])
    world_label = rasterize(scene, origin, world_shape, vs) if labelled else None
    observed = np.zeros(world_shape, bool)
    window = min(world_shape[0], 2 * shape[0])
    own = {}
    for k in range(config.frames):
        sensor = np.array([k * config.speed, 0.0, 0.0])
        points, point_labels, image = _scan(scene_arrays, labels, instances, dirs, sensor, lidar,
                                            np.random.default_rng([config.seed, sequence, k]))  # fmt: skip
        kitti.write_scan(out / "velodyne" / f"{k:06d}.bin", points)
        if not labelled:
            if k % config.voxel_stride == 0:
                kitti.write_voxel_mask(out / "voxels" / f"{k:06d}.bin", voxelize_points(points))
            continue
        kitti.write_point_labels(out / "labels" / f"{k:06d}.label", point_labels)
        # Free space of this position over the part of the world grid it can reach, plus its hit voxels.
        start = int(np.clip(k * step - shape[0], 0, world_shape[0] - window))
        part_origin = origin + np.array([start * vs, 0.0, 0.0])
        part = np.asarray(seen_through(jnp.asarray(sensor, jnp.float32), jnp.asarray(image), jnp.asarray(part_origin),
                                       (window,) + shape[1:], vs, lidar))  # fmt: skip
        observed[start : start + window] |= part
        world_points = points[:, :3] + sensor
        observed |= voxelize_points(world_points, origin=tuple(origin), voxel_size=vs, shape=world_shape)
        if k % config.voxel_stride == 0:
            occupancy = voxelize_points(points)
            free = part[k * step - start : k * step - start + shape[0]]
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
