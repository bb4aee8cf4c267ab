"""Simulated worlds as SemanticKITTI data, so OccMamba trains on the worlds it navigates.

    python -m omega_jax.loop.sim_dataset --out DIR [--world static] [--sequences 2] [--frames 5]

Sequence XX is world XX (its own layout from ``seed + XX``); frame k (file name 5k, the SSC stride) places the
robot at a random free ground pose at time k * frame_dt (movers move). Per frame, in SemanticKITTI's official
layout and with the writers of :mod:`omega_jax.ssc.kitti`:

* ``velodyne/NNNNNN.bin``: a 64-beam spinning LiDAR (+2 to -24.8 deg like the HDL-64E; ``--elevations`` /
  ``--elevation-deg`` / ``--azimuths`` give other sensors, e.g. the closed loop's) on the robot, LiDAR frame
  (x forward, level); remission is a fixed reflectivity per class (simulated, not measured);
* ``labels/NNNNNN.label``: raw ids of the hit objects (:data:`POINT_IDS`);
* ``voxels/NNNNNN.label``: the complete scene on the official 256 x 256 x 32 grid of 0.2 m (origin (0, -25.6, -2) m
  in the LiDAR frame): a voxel gets an object's id (:data:`VOXEL_IDS`) when the object reaches into it (signed
  distance at the centre against the cube's extent along the surface normal: exact for flat faces), and the floor
  is the layer holding z = 0 (the LiDAR sits 0.25 m above the floor, so z = 0 is never on a voxel boundary);
* ``voxels/NNNNNN.bin``: voxels holding scan points; ``.invalid``: voxels that no scan of the sequence (every
  frame's, the sequence being the frame's window) observes; ``.occluded``: voxels the frame's own scan does not see
  through, its occupied voxels included (both by :func:`omega_jax.geometry.visibility.observe`);
* ``poses.txt``: the LiDAR pose of every frame in the world frame (3 x 4 row-major, KITTI convention).

Raw ids: floor -> road (40), walls -> building (50), rings -> fence (51), movers -> moving-other-vehicle (259) for
points and other-vehicle (20) for voxels (both class 5, other-vehicle, after learning_map).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from omega_jax.geometry import primitives, raycast, visibility
from omega_jax.sim import robot, simulator, worlds
from omega_jax.sim._mjx import mjx
from omega_jax.ssc import kitti
from omega_jax.ssc.data import KITTI_ORIGIN, voxelize_points

__all__ = ["POINT_IDS", "VOXEL_IDS", "VOXEL", "FRAME_STRIDE", "ExportArgs", "export", "main"]

POINT_IDS = {0: 0, worlds.FLOOR: 40, worlds.WALL: 50, worlds.RING: 51, worlds.MOVER: 259}
VOXEL_IDS = {**POINT_IDS, worlds.MOVER: 20}
VOXEL = 0.2
FRAME_STRIDE = 5


@dataclasses.dataclass(frozen=True)
class ExportArgs:
    out: Path
    world: str = "static"
    sequences: int = 2
    frames: int = 5
    seed: int = 0
    azimuths: int = 1024
    elevations: int = 64
    elevation_deg: tuple[float, float] = (-24.8, 2.0)  # the HDL-64E's; the closed loop's LiDAR: 16 beams, -15..15
    frame_dt: float = 0.5  # s between frames (the movers move)
    max_range: float = 40.0


def _lidar(args: ExportArgs) -> raycast.Lidar:
    return raycast.Lidar(n_azimuth=args.azimuths, n_elevation=args.elevations, elevation_deg=args.elevation_deg,
                         max_range=args.max_range,
                         offset=robot.LIDAR_OFFSET, cull_k=None, sector_k=None)  # exact: every beam, every primitive


def _lut(ids: dict) -> np.ndarray:
    lut = np.zeros(max(ids) + 1, np.int64)
    for cls, raw in ids.items():
        lut[cls] = raw
    return lut


def _grid_centres_lidar() -> np.ndarray:
    """(256 * 256 * 32, 3) voxel centres in the LiDAR frame, C order (x, y, z)."""
    axes = [np.arange(n) for n in kitti.GRID_SHAPE]
    ijk = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return np.asarray(KITTI_ORIGIN) + (ijk + 0.5) * VOXEL


class _Exporter:
    """The jitted pieces of the export for one world kind (compiled once, reused for every frame)."""

    def __init__(self, args: ExportArgs):
        self.args = args
        self.sim = simulator.make_sim(simulator.SimConfig(world=worlds.world_config(args.world), mode="kinematic"))
        self.lidar = _lidar(args)
        self.centres = _grid_centres_lidar()
        s = self.sim
        robot = s.cfg.robot

        def scene_at(state, t):
            data = state.data.replace(mocap_pos=worlds.mover_state(s.cfg.world, state.layout, t)[0])
            return simulator.scene(s, state.replace(data=mjx.kinematics(simulator.world_model(s, state.layout), data)))

        def frame(state, t, pos, yaw):
            rot = jnp.array([[jnp.cos(yaw), -jnp.sin(yaw), 0.0], [jnp.sin(yaw), jnp.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
            return raycast.scan(self.lidar, scene_at(state, t), pos, rot)

        def solid_class(scn, points, rot):
            return jax.vmap(lambda p: primitives.voxel_class(scn, p, VOXEL / 2, rot))(points)

        self.frame = jax.jit(frame)
        self.scene_at = jax.jit(scene_at)
        self.solid_class = jax.jit(solid_class)
        self.clearance = jax.jit(lambda scn, p: primitives.clearance(scn, p, robot.hull_radius + 0.3)[0])

    def free_pose(self, rng: np.random.Generator, scn) -> tuple[np.ndarray, float]:
        """A random ground pose at least 0.3 m clear of every obstacle."""
        cfg = self.sim.cfg
        half = cfg.world.half_extent - 1.0
        while True:
            pos = np.array([*rng.uniform(-half, half), cfg.robot.wheel_radius], np.float32)
            if float(self.clearance(scn, jnp.asarray(pos))) > 0:
                return pos, float(rng.uniform(-np.pi, np.pi))

    def voxel_labels(self, scn, sensor: np.ndarray, yaw: float) -> np.ndarray:
        """Complete raw-id labels (256, 256, 32) of the grid at this LiDAR pose (0 outside the world)."""
        cfg = self.sim.cfg
        world = self.centres @ _yaw(yaw).T + sensor
        half = cfg.world.half_extent
        inside = np.all(np.abs(world[:, :2]) <= half, axis=1) & (world[:, 2] > -VOXEL / 2) & (world[:, 2] < cfg.world.size[2])
        cls = np.zeros(len(world), np.int64)
        idx = np.flatnonzero(inside)
        # Pad to a multiple of 2^16 so frames share a few compiled shapes.
        padded = np.resize(idx, -(-max(len(idx), 1) // 65536) * 65536)
        rot = jnp.asarray(_yaw(yaw), jnp.float32)
        cls[padded] = np.asarray(self.solid_class(scn, jnp.asarray(world[padded], jnp.float32), rot))
        floor = inside & (world[:, 2] >= -VOXEL / 2) & (world[:, 2] < VOXEL / 2) & (cls == 0)
        cls[floor] = worlds.FLOOR
        return _lut(VOXEL_IDS)[cls].astype(np.uint16).reshape(kitti.GRID_SHAPE)

    def observed(self, sensors: list[np.ndarray], yaws: list[float], dists: list[np.ndarray], k: int):
        """Frame ``k``'s grid as the scans of the sequence observed it: (free, hit) of its own scan and seen, the
        voxels some scan saw through or hit, all bool (256, 256, 32)."""
        to_grid = _yaw(yaws[k]).T
        seen = np.zeros(kitti.GRID_SHAPE, bool)
        for j, (sensor, yaw, dist) in enumerate(zip(sensors, yaws, dists)):
            free, hit = (np.asarray(a) for a in visibility.observe(
                self.lidar, jnp.asarray(dist), jnp.asarray(to_grid @ (sensor - sensors[k]), jnp.float32),
                jnp.asarray(to_grid @ _yaw(yaw), jnp.float32), jnp.asarray(KITTI_ORIGIN, jnp.float32),
                kitti.GRID_SHAPE, VOXEL))  # fmt: skip
            seen |= free | hit
            if j == k:
                own = (free, hit)
        return *own, seen

    def sequence(self, seq: int) -> None:
        args, s = self.args, self.sim
        rng = np.random.default_rng(args.seed + seq)
        layout = worlds.sample_layout(jax.random.key(args.seed + seq), s.cfg.world, s.cfg.robot)
        state = simulator.reset(s, layout)
        root = kitti.sequence_dir(args.out, seq)
        offset = np.asarray(self.lidar.offset, np.float32)
        sensors, yaws, dists, poses = [], [], [], []
        remission = np.array([worlds.REMISSION[c] for c in range(len(worlds.REMISSION))], np.float32)
        for k in range(args.frames):
            t = jnp.asarray(k * args.frame_dt, jnp.float32)
            pos, yaw = self.free_pose(rng, self.scene_at(state, t))
            cloud = self.frame(state, t, jnp.asarray(pos), jnp.asarray(yaw, jnp.float32))
            hit = np.asarray(cloud.hit)
            pts = np.asarray(cloud.points)[hit] - offset
            cls = np.asarray(cloud.cls)[hit]
            name = f"{FRAME_STRIDE * k:06d}"
            kitti.write_scan(root / "velodyne" / f"{name}.bin", np.concatenate([pts, remission[cls][:, None]], 1))
            kitti.write_point_labels(root / "labels" / f"{name}.label", _lut(POINT_IDS)[cls].astype(np.uint32))
            sensor = pos + _yaw(yaw) @ offset
            kitti.write_voxel_labels(root / "voxels" / f"{name}.label", self.voxel_labels(self.scene_at(state, t), sensor, yaw))
            kitti.write_voxel_mask(root / "voxels" / f"{name}.bin", voxelize_points(pts, KITTI_ORIGIN, VOXEL, kitti.GRID_SHAPE))
            sensors.append(sensor)
            yaws.append(yaw)
            dists.append(np.asarray(cloud.dist))
            poses.append(np.concatenate([_yaw(yaw), sensor[:, None]], 1).ravel())
        for k in range(args.frames):
            free, hit, seen = self.observed(sensors, yaws, dists, k)
            name = f"{FRAME_STRIDE * k:06d}"
            kitti.write_voxel_mask(root / "voxels" / f"{name}.invalid", ~seen)
            kitti.write_voxel_mask(root / "voxels" / f"{name}.occluded", ~free | hit)
        np.savetxt(root / "poses.txt", np.array(poses), fmt="%.6e")


def _yaw(yaw: float) -> np.ndarray:
    """(3, 3) rotation by ``yaw`` rad about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def export(args: ExportArgs) -> Path:
    """Write ``args.sequences`` simulated sequences under ``args.out/sequences/``; returns ``args.out``."""
    exporter = _Exporter(args)
    for seq in range(args.sequences):
        exporter.sequence(seq)
    return args.out


def main(argv: list[str] | None = None) -> None:
    """``python -m omega_jax.loop.sim_dataset --out DIR [options]``: the export's command line."""
    out = export(tyro.cli(ExportArgs, args=argv))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
