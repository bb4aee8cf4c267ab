"""Simulated worlds as SemanticKITTI data, so OccMamba trains on the worlds it navigates, seen as the loop sees them.

    python -m omega_jax.loop.sim_dataset --out DIR [--world static] [--splits 2 0 0] [--frames 5]
        [--sensor hdl64|loop-lidar|loop-camera] [--noise.sigma-constant 0.03 ...]
        [--poses ground|ground+air|closed-loop] [--air-fraction 0.5] [--air-height 0.1 2.5]
        [--label-offset 0 112 8 --label-shape 32 32 16]

**Worlds and splits.** ``--splits TRAIN VALID TEST`` worlds (layouts) are exported: world i (train worlds first,
then valid, then test) has layout seed ``seed + i``, so the splits' seeds are disjoint. The sequences follow
SemanticKITTI's split convention (``ssc/semantic-kitti.yaml``, the one :func:`omega_jax.ssc.data.index_split` and
training read): train worlds go round-robin into sequences 00-07, 09, 10, valid worlds into 08, test worlds into
11-21, one world's ``--frames`` frames after the other in its sequence (frame k of the sequence: file name 5k, the
SSC stride). ``splits.json`` at ``--out`` lists every world: split, layout seed, sequence, first frame index.

**Sensor, mounting and noise.** ``--sensor hdl64``: a 64-beam spinning LiDAR (+2 to -24.8 deg like the HDL-64E;
``--elevations`` / ``--elevation-deg`` / ``--azimuths`` / ``--max-range`` change it), every beam against every
primitive; ``loop-lidar`` / ``loop-camera``: the closed loop's :data:`omega_jax.loop.config.LIDAR` (16 beams, 360
deg, 10 m) or :data:`omega_jax.loop.config.CAMERA` (forward, 87 x 58 deg, 80 x 48 rays, 8 m) exactly as the loop
casts them (``raycast.scan`` from the robot's pose, the sensor ``robot.LIDAR_OFFSET`` above its centre), with the
loop's range noise and dropouts ``--noise.*`` (:class:`omega_jax.geometry.sensor_noise.NoiseConfig`; presets
``D435I_NOISE``, ``LIDAR_NOISE``; one fixed draw per layout seed and frame from ``--noise-seed``).

**Poses.** ``ground``: random free ground poses (the robot 0.3 m clear of every obstacle, random yaw), frame k at
time k * frame_dt (movers move); ``ground+air``: each frame airborne with probability ``--air-fraction``, the
robot's centre at a height uniform in ``--air-height`` (m), level, clear as on the ground; ``closed-loop``: the
poses (position and full orientation) of the robot in a closed-loop run of the world without perception
(:class:`omega_jax.loop.closed_loop.ClosedLoop` with the export's loop sensor and noise, ``--loop-time-limit``),
``--frames`` ticks evenly spread over the run until its outcome, each at its tick's time.

**Labelled box.** ``--label-offset X Y Z --label-shape NX NY NZ`` (voxels of the official grid; default the whole
grid) label and observe only that box of every frame's grid: voxels outside it are written empty, ``.invalid``
and ``.occluded``. The loop's network sees only its crop (``--label-offset 0 112 8 --label-shape 32 32 16``, as
``train.py --data.crop-offset 0 112 8 --data.crop-shape 32 32 16`` reads it), which labels about 1/64 of the voxels.

**The grid as the loop places it.** Points and voxels are in the network's *virtual LiDAR frame*
(:mod:`omega_jax.loop.perception`): the robot's x, y and yaw, level, ``robot.LIDAR_OFFSET`` above the floor even
when the robot flies. Per frame, in SemanticKITTI's official layout and with the writers of :mod:`omega_jax.ssc.kitti`
(each file written atomically):

* ``velodyne/NNNNNN.bin``: the scan's returns in that frame (on the ground and level: the LiDAR frame, x forward);
  remission is a fixed reflectivity per class (simulated, not measured);
* ``labels/NNNNNN.label``: raw ids of the hit objects (:data:`POINT_IDS`);
* ``voxels/NNNNNN.label``: the complete scene on the official 256 x 256 x 32 grid of 0.2 m (origin (0, -25.6, -2) m
  in that frame): a voxel gets an object's id (:data:`VOXEL_IDS`) when the object reaches into it (signed
  distance at the centre against the cube's extent along the surface normal: exact for flat faces), and the floor
  is the layer holding z = 0 (the frame sits 0.25 m above the floor, so z = 0 is never on a voxel boundary);
* ``voxels/NNNNNN.bin``: voxels holding scan points; ``.invalid``: voxels that no scan of the frame's window (the
  frames of the same world at most ``--window`` frames away) observes; ``.occluded``: voxels the frame's own scan
  does not see through, its occupied voxels included (both by :func:`omega_jax.geometry.visibility.observe`, which
  for the camera sees only its frustum);
* ``poses.txt``: the pose of every frame's (virtual LiDAR) frame in its world (3 x 4 row-major, KITTI convention:
  it maps the frame's points into the world); ``sensor_poses.txt``: the sensor's own pose in its world (the height
  it flew at, the robot's tilt), same format.

A sequence's ``poses.txt`` grows one world at a time (rewritten atomically after the world's frames): an export
run again with the same arguments skips the worlds already there (an interrupted export resumes).

Raw ids: floor -> road (40), walls -> building (50), rings -> fence (51), movers -> moving-other-vehicle (259) for
points and other-vehicle (20) for voxels (both class 5, other-vehicle, after learning_map).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from omega_jax.geometry import primitives, raycast, sensor_noise, visibility
from omega_jax.loop import config as loop_config
from omega_jax.loop import perception
from omega_jax.sim import control, robot, simulator, worlds
from omega_jax.sim._mjx import mjx
from omega_jax.ssc import kitti
from omega_jax.ssc.data import KITTI_ORIGIN, voxelize_points

__all__ = ["FRAME_STRIDE", "POINT_IDS", "POSES", "SENSORS", "SPLITS", "VOXEL", "VOXEL_IDS", "ExportArgs", "WorldPlan",
           "export", "main", "plan_worlds"]

POINT_IDS = {0: 0, worlds.FLOOR: 40, worlds.WALL: 50, worlds.RING: 51, worlds.MOVER: 259}
VOXEL_IDS = {**POINT_IDS, worlds.MOVER: 20}
VOXEL = 0.2
FRAME_STRIDE = 5
_BLOCKS = (8, 2)  # voxels per side of the blocks voxel_labels skips when no obstacle reaches into them
SPLITS = ("train", "valid", "test")
SENSORS = ("hdl64", "loop-lidar", "loop-camera")
POSES = ("ground", "ground+air", "closed-loop")
_NO_NOISE = sensor_noise.NoiseConfig()


@dataclasses.dataclass(frozen=True)
class ExportArgs:
    """The export's command line (lengths m, times s, angles deg)."""

    out: Path  # dataset root: sequences/XX/... and splits.json are written here
    world: str = "static"  # world kind: static, dynamic or toy
    splits: tuple[int, int, int] = (2, 0, 0)  # worlds (layouts) in train, valid, test
    frames: int = 5  # frames per world
    seed: int = 0  # layout seed of the first world (world i: seed + i; train, then valid, then test)
    sensor: Literal["hdl64", "loop-lidar", "loop-camera"] = "hdl64"  # hdl64, or the loop's LIDAR / CAMERA
    noise: sensor_noise.NoiseConfig = _NO_NOISE  # range noise and dropouts (default none)
    noise_seed: int = 0  # the noise's draws: one per (noise_seed, layout seed, frame)
    poses: Literal["ground", "ground+air", "closed-loop"] = "ground"
    air_fraction: float = 0.5  # ground+air: probability that a frame is airborne
    air_height: tuple[float, float] = (0.1, 2.5)  # ground+air: range of the robot centre's height in the air, m
    loop_time_limit: float = 40.0  # closed-loop: s of each run (the loop's time limit)
    loop_batch: int = 4  # closed-loop: worlds per closed-loop run
    window: int = 5  # frames (of the same world, either side) whose scans decide a frame's .invalid
    label_offset: tuple[int, int, int] = (0, 0, 0)  # first voxel (x, y, z) of the labelled box of the grid
    label_shape: tuple[int, int, int] = kitti.GRID_SHAPE  # voxels of the labelled box (default: the whole grid)
    frame_dt: float = 0.5  # s between frames of ground / ground+air poses (the movers move)
    azimuths: int = 1024  # hdl64: beams per revolution
    elevations: int = 64  # hdl64: beam rows
    elevation_deg: tuple[float, float] = (-24.8, 2.0)  # hdl64: lowest and highest beam
    max_range: float = 40.0  # hdl64: m

    def __post_init__(self):
        worlds.world_config(self.world)  # ValueError naming the unknown kind
        if self.sensor not in SENSORS:
            raise ValueError(f"--sensor must be one of {SENSORS}, got {self.sensor!r}")
        if self.poses not in POSES:
            raise ValueError(f"--poses must be one of {POSES}, got {self.poses!r}")
        if len(self.splits) != 3 or min(self.splits) < 0 or sum(self.splits) < 1:
            raise ValueError(f"--splits must be three world counts >= 0 (train valid test), not all 0; got {self.splits}")
        for name in ("frames", "loop_batch", "azimuths", "elevations"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.window < 0:
            raise ValueError(f"--window must be >= 0, got {self.window}")
        if (len(self.label_offset) != 3 or len(self.label_shape) != 3 or min(self.label_offset) < 0
                or min(self.label_shape) < 1
                or any(o + n > g for o, n, g in zip(self.label_offset, self.label_shape, kitti.GRID_SHAPE))):
            raise ValueError(f"--label-offset {self.label_offset} and --label-shape {self.label_shape} must give a box "
                             f"of voxels inside the {kitti.GRID_SHAPE} grid")
        for name in ("frame_dt", "loop_time_limit", "max_range"):
            if not getattr(self, name) > 0:
                raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.air_fraction <= 1.0:
            raise ValueError(f"--air-fraction must be in [0, 1], got {self.air_fraction}")
        lo, hi = self.air_height
        if not 0.0 < lo <= hi:
            raise ValueError(f"--air-height must be 0 < low <= high (m), got {self.air_height}")
        if self.noise.active and self.sensor == "hdl64":
            raise ValueError("--noise applies to the loop's sensors: pass --sensor loop-lidar or loop-camera")

    @property
    def label_box(self) -> tuple[slice, slice, slice]:
        """The labelled box as an index of the (256, 256, 32) grid."""
        return tuple(slice(o, o + n) for o, n in zip(self.label_offset, self.label_shape))

    def to_json(self) -> dict:
        """The arguments as JSON (``out`` left out: a moved export is the same export)."""
        d = dataclasses.asdict(self)
        del d["out"]
        return json.loads(json.dumps(d))


@dataclasses.dataclass(frozen=True)
class WorldPlan:
    """Where one world goes: its index, split, layout seed, sequence and first frame index in that sequence."""

    index: int
    split: str
    seed: int
    sequence: int
    first_frame: int


def plan_worlds(args: ExportArgs) -> list[WorldPlan]:
    """Every world of the export by SemanticKITTI's split convention (see the module docstring)."""
    sequences = kitti.load_label_config().split
    plans, index = [], 0
    for split, count in zip(SPLITS, args.splits):
        seqs = sequences[split]
        for j in range(count):
            plans.append(WorldPlan(index, split, args.seed + index, int(seqs[j % len(seqs)]),
                                   (j // len(seqs)) * args.frames))
            index += 1
    return plans


def _sensor(args: ExportArgs) -> raycast.Lidar | raycast.DepthCamera:
    if args.sensor == "loop-lidar":
        return loop_config.LIDAR
    if args.sensor == "loop-camera":
        return loop_config.CAMERA
    return raycast.Lidar(n_azimuth=args.azimuths, n_elevation=args.elevations, elevation_deg=args.elevation_deg,
                         max_range=args.max_range,
                         offset=robot.LIDAR_OFFSET, cull_k=None, sector_k=None)  # exact: every beam, every primitive


def _lut(ids: dict) -> np.ndarray:
    lut = np.zeros(max(ids) + 1, np.int64)
    for cls, raw in ids.items():
        lut[cls] = raw
    return lut


def _grid_centres_lidar() -> np.ndarray:
    """(256 * 256 * 32, 3) voxel centres in the grid's (virtual LiDAR) frame, C order (x, y, z)."""
    axes = [np.arange(n) for n in kitti.GRID_SHAPE]
    ijk = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return np.asarray(KITTI_ORIGIN) + (ijk + 0.5) * VOXEL


def _pose_row(rot: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(12,) the KITTI pose row (3 x 4, row-major) of a frame with axes ``rot`` (3, 3) at ``origin`` (3,)."""
    return np.concatenate([rot, np.asarray(origin)[:, None]], 1).ravel()


@dataclasses.dataclass
class _Frame:
    """One frame's scan, in world coordinates: the grid's origin (3,) and axes (3, 3), the sensor's position (3,)
    and axes (3, 3), the scan's ranges dist (R,) m (inf: no return), and the flat indices of the voxels of its
    own grid holding its written points (``voxels/*.bin``)."""

    grid_origin: np.ndarray
    grid_rot: np.ndarray
    sensor: np.ndarray
    sensor_rot: np.ndarray
    dist: np.ndarray
    occupied: np.ndarray


class _Exporter:
    """The jitted pieces of the export for one world kind and sensor (compiled once, reused for every frame)."""

    def __init__(self, args: ExportArgs):
        self.args = args
        self.sim = simulator.make_sim(simulator.SimConfig(world=worlds.world_config(args.world), mode="kinematic"))
        self.sensor = _sensor(args)
        self.centres = _grid_centres_lidar()
        self._traces: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        s = self.sim
        hull = s.cfg.robot.hull_radius
        sensor, noise = self.sensor, args.noise

        def scene_at(state, t):
            data = state.data.replace(mocap_pos=worlds.mover_state(s.cfg.world, state.layout, t)[0])
            return simulator.scene(s, state.replace(data=mjx.kinematics(simulator.world_model(s, state.layout), data)))

        def frame(state, t, pos, rot, key):
            cloud = raycast.scan(sensor, scene_at(state, t), pos, rot)
            if noise.active:
                cloud, _ = sensor_noise.add_noise(noise, sensor, key, cloud)
            return cloud

        def solid_class(scn, points, rot):
            return jax.vmap(lambda p: primitives.voxel_class(scn, p, VOXEL / 2, rot))(points)

        self.frame = jax.jit(frame)
        self.scene_at = jax.jit(scene_at)
        self.solid_class = jax.jit(solid_class)
        self.clearance = jax.jit(lambda scn, p: primitives.clearance(scn, p, hull + 0.3)[0])
        self.block_clear = jax.jit(lambda scn, p, r: jax.vmap(lambda q: primitives.clearance(scn, q, r)[0] > 0)(p))

    # -- poses -------------------------------------------------------------------------------------------------

    def free_pose(self, rng: np.random.Generator, state, t: float, height: float) -> np.ndarray:
        """A random position (3,) with the robot's centre at ``height`` m, at least 0.3 m clear of every obstacle
        at time ``t``."""
        half = self.sim.cfg.world.half_extent - 1.0
        scn = self.scene_at(state, jnp.asarray(t, jnp.float32))
        while True:
            pos = np.array([*rng.uniform(-half, half), height], np.float32)
            if float(self.clearance(scn, jnp.asarray(pos))) > 0:
                return pos

    def sampled_poses(self, plan: WorldPlan, state) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """(time s, robot position (3,), body-to-world rotation (3, 3)) of each frame: ground / ground+air."""
        args = self.args
        rng = np.random.default_rng(plan.seed)
        wheel = self.sim.cfg.robot.wheel_radius
        poses = []
        for k in range(args.frames):
            t = k * args.frame_dt
            air = args.poses == "ground+air" and rng.random() < args.air_fraction
            height = rng.uniform(*args.air_height) if air else wheel
            pos = self.free_pose(rng, state, t, height)
            poses.append((t, pos, _yaw(rng.uniform(-np.pi, np.pi))))
        return poses

    def loop_poses(self, plan: WorldPlan, pending: list[WorldPlan]) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """The frames' poses from a closed-loop run of the world (run with up to ``loop_batch`` - 1 of the
        ``pending`` worlds after it, whose traces are kept for them)."""
        if plan.seed not in self._traces:
            # Imported here: the loop is built only for closed-loop poses.
            from omega_jax.loop import closed_loop
            from omega_jax.loop import state as loop_state

            args = self.args
            batch = [plan, *[p for p in pending if p.seed not in self._traces and p.seed != plan.seed]][:args.loop_batch]
            sensor = self.sensor if args.sensor != "hdl64" else loop_config.LIDAR
            cfg = loop_config.LoopConfig(
                sim=dataclasses.replace(loop_config.LoopConfig().sim, world=self.sim.cfg.world),
                sensing=loop_config.SensingConfig(sensor=sensor, noise=args.noise), time_limit=args.loop_time_limit)
            loop = closed_loop.ClosedLoop(cfg)
            keys = jnp.stack([jax.random.key_data(jax.random.key(p.seed)) for p in batch])
            layouts = jax.vmap(lambda k: worlds.sample_layout(jax.random.wrap_key_data(k), cfg.sim.world,
                                                              cfg.sim.robot))(keys)
            _, trace = loop.run(layouts)
            for w, p in enumerate(batch):
                running = np.flatnonzero(trace.outcome[:, w] == loop_state.RUNNING)
                ticks = running if len(running) else np.array([0])
                times = (ticks + 1) * cfg.tick_dt  # a tick's trace is its state after the tick's physics
                self._traces[p.seed] = (times, trace.pos[ticks, w], trace.quat[ticks, w])
        times, pos, quat = self._traces.pop(plan.seed)
        pick = np.round(np.linspace(0, len(times) - 1, self.args.frames)).astype(int)
        rots = np.asarray(jax.vmap(control.quat_to_rot)(jnp.asarray(quat[pick])))
        return [(float(times[i]), np.asarray(pos[i], np.float32), rots[n].astype(np.float64))
                for n, i in enumerate(pick)]

    # -- labels ------------------------------------------------------------------------------------------------

    def voxel_labels(self, scn, origin: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Complete raw-id labels (256, 256, 32) of the grid at ``origin`` (3,) with yaw-only axes ``rot`` (3, 3)
        (0 outside the world and outside the labelled box). Blocks of 8^3, then 2^3 voxels that no obstacle
        reaches into (the sphere around the block is clear) are empty without a per-voxel test."""
        cfg = self.sim.cfg
        world = self.centres @ rot.T + origin
        half = cfg.world.half_extent
        inside = np.all(np.abs(world[:, :2]) <= half, axis=1) & (world[:, 2] > -VOXEL / 2) & (world[:, 2] < cfg.world.size[2])
        box = np.zeros(kitti.GRID_SHAPE, bool)
        box[self.args.label_box] = True
        inside &= box.reshape(-1)
        busy = box
        for block in _BLOCKS:  # coarse to fine: only the blocks inside busy coarser blocks are tested
            shape = tuple(n // block for n in kitti.GRID_SHAPE)
            candidate = busy.reshape(shape[0], block, shape[1], block, shape[2], block).any(axis=(1, 3, 5))
            ijk = np.argwhere(candidate)
            centres = np.asarray(KITTI_ORIGIN) + (ijk + 0.5) * block * VOXEL
            reach = np.sqrt(3) * block * VOXEL / 2 + 0.05  # an obstacle in a voxel of the block comes this near
            clear = np.zeros(len(ijk), bool)
            if len(ijk):
                padded = np.resize(np.arange(len(ijk)), -(-len(ijk) // 4096) * 4096)
                clear[padded] = np.asarray(self.block_clear(scn, jnp.asarray(centres[padded] @ rot.T + origin, jnp.float32),
                                                            jnp.float32(reach)))
            coarse = np.zeros(shape, bool)
            coarse[tuple(ijk[~clear].T)] = True
            for axis in range(3):
                coarse = np.repeat(coarse, block, axis=axis)
            busy = coarse
        cls = np.zeros(len(world), np.int64)
        idx = np.flatnonzero(inside & busy.reshape(-1))
        if len(idx):
            # Pad to a multiple of 2^14 so frames share a few compiled shapes.
            padded = np.resize(idx, -(-len(idx) // 16384) * 16384)
            cls[padded] = np.asarray(self.solid_class(scn, jnp.asarray(world[padded], jnp.float32),
                                                      jnp.asarray(rot, jnp.float32)))
        floor = inside & (world[:, 2] >= -VOXEL / 2) & (world[:, 2] < VOXEL / 2) & (cls == 0)
        cls[floor] = worlds.FLOOR
        return _lut(VOXEL_IDS)[cls].astype(np.uint16).reshape(kitti.GRID_SHAPE)

    def observed(self, frames: list[_Frame], k: int):
        """Frame ``k``'s grid as the scans of its window observed it: (free, hit) of its own scan and seen, the
        voxels some scan saw through or hit, all bool (256, 256, 32). The own scan's hit voxels are those of its
        written points (``voxels/*.bin``), so that rounding never puts an occupied voxel outside the observed.
        Outside the labelled box nothing is observed (so it is ``.invalid`` and ``.occluded``)."""
        me = frames[k]
        to_grid = me.grid_rot.T
        box = self.args.label_box
        corner = np.asarray(KITTI_ORIGIN) + np.asarray(self.args.label_offset) * VOXEL  # the labelled box's
        seen = np.zeros(kitti.GRID_SHAPE, bool)
        lo, hi = max(0, k - self.args.window), min(len(frames), k + self.args.window + 1)
        for j in range(lo, hi):
            f = frames[j]
            free_box, hit_box = visibility.observe(
                self.sensor, jnp.asarray(f.dist), jnp.asarray(to_grid @ (f.sensor - me.grid_origin), jnp.float32),
                jnp.asarray(to_grid @ f.sensor_rot, jnp.float32), jnp.asarray(corner, jnp.float32),
                self.args.label_shape, VOXEL)  # fmt: skip
            free, hit = np.zeros(kitti.GRID_SHAPE, bool), np.zeros(kitti.GRID_SHAPE, bool)
            free[box], hit[box] = np.asarray(free_box), np.asarray(hit_box)
            if j == k:
                hit = np.zeros(free.size, bool)
                hit[f.occupied] = True
                hit = hit.reshape(free.shape)
                own = (free, hit)
            seen |= free | hit
        outside = np.ones(kitti.GRID_SHAPE, bool)
        outside[box] = False
        seen &= ~outside
        return *own, seen

    # -- one world ---------------------------------------------------------------------------------------------

    def world(self, plan: WorldPlan, pending: list[WorldPlan]) -> None:
        """Write the frames of one world into its sequence and append their poses to the sequence's files."""
        args, s = self.args, self.sim
        layout = worlds.sample_layout(jax.random.key(plan.seed), s.cfg.world, s.cfg.robot)
        state = simulator.reset(s, layout)
        poses = self.loop_poses(plan, pending) if args.poses == "closed-loop" else self.sampled_poses(plan, state)
        root = kitti.sequence_dir(args.out, plan.sequence)
        offset = np.asarray(self.sensor.offset, np.float64)
        wheel = s.cfg.robot.wheel_radius
        remission = np.array([worlds.REMISSION[c] for c in range(len(worlds.REMISSION))], np.float32)
        noise_key = jax.random.fold_in(jax.random.key(args.noise_seed), plan.seed)
        frames = []
        for k, (t, pos, rot) in enumerate(poses):
            t = jnp.asarray(t, jnp.float32)
            cloud = self.frame(state, t, jnp.asarray(pos, jnp.float32), jnp.asarray(rot, jnp.float32),
                               jax.random.fold_in(noise_key, k))
            yaw = np.arctan2(rot[1, 0], rot[0, 0])
            grid_origin, grid_rot = (np.asarray(a, np.float64) for a in perception._frame(
                jnp.asarray(pos, jnp.float32), jnp.asarray(yaw, jnp.float32), wheel))  # the loop's network grid
            hit = np.asarray(cloud.hit)
            world_pts = pos + np.asarray(cloud.points, np.float64)[hit] @ rot.T
            pts = ((world_pts - grid_origin) @ grid_rot).astype(np.float32)
            cls = np.asarray(cloud.cls)[hit]
            name = f"{FRAME_STRIDE * (plan.first_frame + k):06d}"
            kitti.write_scan(root / "velodyne" / f"{name}.bin", np.concatenate([pts, remission[cls][:, None]], 1))
            kitti.write_point_labels(root / "labels" / f"{name}.label", _lut(POINT_IDS)[cls].astype(np.uint32))
            kitti.write_voxel_labels(root / "voxels" / f"{name}.label",
                                     self.voxel_labels(self.scene_at(state, t), grid_origin, grid_rot))
            occupancy = voxelize_points(pts, KITTI_ORIGIN, VOXEL, kitti.GRID_SHAPE)
            kitti.write_voxel_mask(root / "voxels" / f"{name}.bin", occupancy)
            frames.append(_Frame(grid_origin, grid_rot, pos + rot @ offset, rot, np.asarray(cloud.dist),
                                 np.flatnonzero(occupancy)))
        for k in range(len(frames)):
            free, hit, seen = self.observed(frames, k)
            name = f"{FRAME_STRIDE * (plan.first_frame + k):06d}"
            kitti.write_voxel_mask(root / "voxels" / f"{name}.invalid", ~seen)
            kitti.write_voxel_mask(root / "voxels" / f"{name}.occluded", ~free | hit)
        # The sensor's poses first, the frames' last: a world counts as written once poses.txt holds it.
        for file, rows in (("sensor_poses.txt", [_pose_row(f.sensor_rot, f.sensor) for f in frames]),
                           ("poses.txt", [_pose_row(f.grid_rot, f.grid_origin) for f in frames])):
            _append_rows(root / file, plan.first_frame, rows)


def _read_rows(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.is_file() else []


def _append_rows(path: Path, first: int, rows: list[np.ndarray]) -> None:
    """Rewrite ``path`` atomically with its first ``first`` lines and then ``rows`` (pose rows, 12 numbers each)."""
    kept = _read_rows(path)[:first]
    if len(kept) != first:
        raise RuntimeError(f"{path}: expected {first} pose rows before this world, found {len(kept)}")
    lines = kept + [" ".join(f"{v:.6e}" for v in row) for row in rows]
    kitti.write_atomic(path, ("\n".join(lines) + "\n").encode())


def _written(args: ExportArgs, plan: WorldPlan) -> bool:
    """Whether the world's frames are in place (its sequence's poses.txt holds them)."""
    return len(_read_rows(kitti.sequence_dir(args.out, plan.sequence) / "poses.txt")) >= plan.first_frame + args.frames


def _yaw(yaw: float) -> np.ndarray:
    """(3, 3) rotation by ``yaw`` rad about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _write_plan(args: ExportArgs, plans: list[WorldPlan]) -> None:
    """``splits.json``: the arguments, each split's layout seeds and sequences, and every world's place; an
    existing one must hold the same arguments (the export resumes) or the export stops."""
    path = args.out / "splits.json"
    doc = {"args": args.to_json(),
           "splits": {split: {"layout_seeds": [p.seed for p in plans if p.split == split],
                              "sequences": sorted({p.sequence for p in plans if p.split == split})} for split in SPLITS},
           "worlds": [dataclasses.asdict(p) for p in plans]}
    if path.is_file():
        old = json.loads(path.read_text())
        # Arguments added since the export was written read as their defaults.
        if {**ExportArgs(out=args.out).to_json(), **old.get("args", {})} != doc["args"]:
            raise ValueError(f"--out {args.out} holds an export made with other arguments ({path}); "
                             "pass the same arguments to resume it, or another --out")
        return
    kitti.write_atomic(path, (json.dumps(doc, indent=1) + "\n").encode())


def export(args: ExportArgs, progress=None) -> Path:
    """Write the export's worlds under ``args.out/sequences/`` and ``args.out/splits.json``, skipping worlds
    already written by an export of the same arguments; returns ``args.out``. progress: optional callable(plan)
    after each world written."""
    plans = plan_worlds(args)
    _write_plan(args, plans)
    todo = [p for p in plans if not _written(args, p)]
    if not todo:
        return args.out
    exporter = _Exporter(args)
    for n, plan in enumerate(todo):
        exporter.world(plan, todo[n + 1:])
        if progress is not None:
            progress(plan)
    return args.out


def main(argv: list[str] | None = None) -> None:
    """``python -m omega_jax.loop.sim_dataset --out DIR [options]``: the export's command line."""
    args = tyro.cli(ExportArgs, args=argv)
    out = export(args, progress=lambda p: print(f"world {p.index} ({p.split}, seed {p.seed}) -> sequence "
                                                f"{p.sequence:02d} frames {p.first_frame}..", flush=True))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
