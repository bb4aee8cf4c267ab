"""The completion network in the closed loop: LiDAR cloud -> network grid -> predicted obstacles in the local map.

The network sees what the SemanticKITTI-format export (:mod:`omega_jax.loop.sim_dataset`) gives it in training: points
in a *virtual LiDAR frame* (the robot's x, y and yaw, level, ``robot.LIDAR_OFFSET`` above the floor even when
the robot flies, so its grid stays anchored to the floor as in every training frame), with the export's per-class
remission, and the occupancy of the voxels holding points. Its grid is a crop of the official 256 x 256 x 32 grid
of 0.2 m (origin (0, -25.6, -2) m): :data:`GRID` takes voxels x 0..31, y 112..143, z 8..23, i.e. 6.4 m ahead,
6.4 m across and 3.2 m up from 0.15 m below the floor, which covers the planner's local map ahead of the robot
at about a quarter of the cost of a 64 x 64 crop (a quarter of its voxels).

Predicted classes other than empty and the ground classes are obstacles; they are resampled onto the local map's
voxel centres and fused by :func:`omega_jax.mapping.local_map.mark_predicted` (the query-based update).
"""

from __future__ import annotations

import dataclasses
import itertools
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from omega_jax.geometry import primitives
from omega_jax.geometry.primitives import Scene
from omega_jax.mapping import local_map
from omega_jax.sim import robot, worlds
from omega_jax.ssc import checkpoint, kitti, registry

__all__ = ["GRID", "GROUND_CLASSES", "MOVER_CLASSES", "PRETRAINED", "PRETRAINED_CAMERA", "GridConfig", "ORACLE_GRID", "MAP_ORACLE_GRID", "Perception",
           "random_perception", "checkpoint_perception", "load_perception", "obstacle_classes", "network_inputs",
           "to_local_map", "predict_obstacles", "oracle_obstacles"]

# Crop of the official grid used by the closed loop (and by the pretrained tiny model).
GRID = {"grid_shape": (32, 32, 16), "origin": (0.0, -3.2, -0.4), "voxel_size": 0.2}
GROUND_CLASSES = ("road", "parking", "sidewalk", "other-ground", "terrain")
# SemanticKITTI's classes of things that move (vehicles and people); the export labels the movers other-vehicle.
MOVER_CLASSES = ("car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist", "motorcyclist")
PRETRAINED = checkpoint.PRETRAINED_DIR / "occmamba_tiny_sim"
# The tiny OccMamba trained on the loop's depth camera with its noise, 30 % of the frames airborne
# (``bench/train_pretrained.sh``'s camera recipe); not yet the default (``--checkpoint`` selects it).
PRETRAINED_CAMERA = checkpoint.PRETRAINED_DIR / "occmamba_tiny_camera"


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """A completion grid in the virtual LiDAR frame: shape (X, Y, Z) voxels, origin (3,) m of its corner, voxel
    size m (the fields of every network config that the loop reads)."""

    grid_shape: tuple[int, int, int]
    origin: tuple[float, float, float]
    voxel_size: float


ORACLE_GRID = GridConfig(**GRID)  # the oracle completion's grid: the loop network's
# The map oracle's grid: 9.6 x 9.6 m around the robot, so that it covers the 6.4 x 6.4 m local map at any yaw, and
# from the network grid's floor up past the map's top.
MAP_ORACLE_GRID = GridConfig(grid_shape=(48, 48, 17), origin=(-4.8, -4.8, -0.4), voxel_size=0.2)


@dataclasses.dataclass(frozen=True, eq=False)
class Perception:
    """A network ready for the loop: its registry name, config (grid_shape, origin, voxel_size in the LiDAR frame),
    graph definition and weights (an ``nnx.State``, passed to the jitted loop as an argument), and where the
    weights came from (``source``: a checkpoint path or ``"random"``)."""

    name: str
    config: Any
    graphdef: Any
    state: Any
    source: str

    def logits(self, state, points: jax.Array, point_mask: jax.Array, occupancy: jax.Array) -> jax.Array:
        """(B, X, Y, Z, classes) float32 logits of the network in eval mode on a batch."""
        return nnx.merge(self.graphdef, state)(points, point_mask, occupancy).logits


def random_perception(name: str = "occmamba", preset: str = "tiny", seed: int = 0) -> Perception:
    """Network ``name`` at ``preset`` on :data:`GRID` with random (initialiser) weights, inference only."""
    config = registry.make_config(name, preset, **GRID)
    if "aux_heads" in {f.name for f in dataclasses.fields(config)}:  # LMSCNet and SCONet have no such switch
        config = dataclasses.replace(config, aux_heads=False)
    model = registry.init_model(registry.get_spec(name), config, seed)
    model.eval()
    graphdef, state = nnx.split(model)
    return Perception(name, config, graphdef, state, "random")


def checkpoint_perception(path: str | Path) -> Perception:
    """A train.py checkpoint (``omega_jax.ssc.checkpoint.load_inference``) as a loop network."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"--checkpoint {path}: no such file or folder")
    name, config, state = checkpoint.load_inference(path)
    spec = registry.get_spec(name)
    abstract = nnx.eval_shape(lambda: spec.module(config, rngs=nnx.Rngs(0)))
    abstract.eval()
    return Perception(name, config, nnx.graphdef(abstract), state, str(path))


def load_perception(name: str = "occmamba", checkpoint: str | Path | None = None, seed: int = 0) -> Perception:
    """The loop's network: ``checkpoint`` if given, else the shipped pretrained tiny OccMamba when present (for
    ``name == "occmamba"``), else random weights with a warning (results then say nothing about perception)."""
    if checkpoint is not None:
        return checkpoint_perception(checkpoint)
    registry.get_spec(name)  # a clear error for an unknown network before anything is built
    if name == "occmamba" and PRETRAINED.exists():
        return checkpoint_perception(PRETRAINED)
    warnings.warn(f"perception {name!r}: no pretrained weights ({PRETRAINED} missing, no --checkpoint); "
                  "using randomly initialised weights", stacklevel=2)
    return random_perception(name, seed=seed)


def obstacle_classes(num_classes: int, movers: bool = True) -> np.ndarray:
    """(num_classes,) bool: the learning classes that are obstacles (neither empty nor ground; without
    ``movers``, not :data:`MOVER_CLASSES` either)."""
    names = kitti.load_label_config().class_names[:num_classes]
    return np.array([i > 0 and n not in GROUND_CLASSES and (movers or n not in MOVER_CLASSES)
                     for i, n in enumerate(names)])


def _frame(pos: jax.Array, yaw: jax.Array, wheel_radius: float) -> tuple[jax.Array, jax.Array]:
    """Origin (3,) and rotation (3, 3) (LiDAR to world) of the virtual LiDAR frame."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    rot = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    height = wheel_radius + robot.LIDAR_OFFSET[2]
    return jnp.array([pos[0], pos[1], height]) + rot @ jnp.array([*robot.LIDAR_OFFSET[:2], 0.0]), rot


def network_inputs(config, world_points: jax.Array, hit: jax.Array, cls: jax.Array, pos: jax.Array, yaw: jax.Array,
                   wheel_radius: float) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One world's network inputs from a scan: world_points (R, 3) m, hit (R,) bool, cls (R,) scene classes, robot
    pos (3,) and yaw () -> points (R, 4) (virtual LiDAR frame, remission), point_mask (R,) (returns inside the
    grid), occupancy (X, Y, Z) uint8 (voxels holding a point)."""
    origin, rot = _frame(pos, yaw, wheel_radius)
    local = (world_points - origin) @ rot
    remission = jnp.asarray([worlds.REMISSION[c] for c in range(len(worlds.REMISSION))], jnp.float32)[cls]
    ijk = jnp.floor((local - jnp.asarray(config.origin)) / config.voxel_size).astype(jnp.int32)
    inside = hit & jnp.all((ijk >= 0) & (ijk < jnp.asarray(config.grid_shape)), axis=-1)
    flat = jnp.ravel_multi_index(tuple(ijk.T), config.grid_shape, mode="clip")
    occupancy = jnp.zeros(int(np.prod(config.grid_shape)), jnp.uint8).at[flat].max(inside.astype(jnp.uint8))
    points = jnp.where(inside[:, None], jnp.concatenate([local, remission[:, None]], -1), 0.0)
    return points, inside, occupancy.reshape(config.grid_shape)


# Half-width (grid voxels) of the tie band at the grid's voxel faces in :func:`to_local_map`.
FACE_TIE = 0.01


def to_local_map(config, map_cfg: local_map.MapConfig, m: local_map.LocalMap, obstacle: jax.Array, pos: jax.Array,
                 yaw: jax.Array, wheel_radius: float) -> tuple[jax.Array, jax.Array]:
    """The network's obstacle voxels (grid (X, Y, Z) bool, virtual LiDAR frame of the robot at ``pos`` / ``yaw``
    when it was scanned) looked up at the local map's voxel centres: (map X, Y, Z) bool obstacles, and (map X,
    Y, Z) bool the map voxels inside the network's grid.

    A map centre within :data:`FACE_TIE` grid voxels of a grid voxel's face takes both voxels beside the face and
    is an obstacle (or inside) only if both are: a map voxel split evenly by the face is at most half filled. This
    is not a corner case: in z the 0.1 m map voxels from the floor and the 0.2 m grid from 0.15 m below it put
    every other map centre on a face, where float rounding would otherwise pick a side, differently on other
    devices (a wall 2 m high became 2.1 m high on a GPU, closing the way over it)."""
    origin, rot = _frame(pos, yaw, wheel_radius)
    local = (local_map.voxel_centres(map_cfg, m) - origin) @ rot
    u = (local - jnp.asarray(config.origin)) / config.voxel_size  # (X, Y, Z, 3) continuous grid coordinates
    shape = jnp.asarray(config.grid_shape)
    obstacle_all = inside_all = True
    for offset in itertools.product((-FACE_TIE, FACE_TIE), repeat=3):  # the 8 corners of the tie box
        ijk = jnp.floor(u + jnp.asarray(offset, u.dtype)).astype(jnp.int32)
        inside = jnp.all((ijk >= 0) & (ijk < shape), axis=-1)
        ijk = jnp.clip(ijk, 0, shape - 1)
        obstacle_all = obstacle_all & inside & obstacle[ijk[..., 0], ijk[..., 1], ijk[..., 2]]
        inside_all = inside_all & inside
    return obstacle_all, inside_all


def predict_obstacles(perception: Perception, state, points: jax.Array, point_mask: jax.Array,
                      occupancy: jax.Array, threshold: float | None = None,
                      movers: bool = True) -> tuple[jax.Array, jax.Array]:
    """Obstacle voxels (B, X, Y, Z) bool of a batch, and whether each world's logits were finite (B,) (a world with
    non-finite logits predicts nothing). A voxel is an obstacle when its arg-max class is one, or, with
    ``threshold``, when the softmax mass of the obstacle classes is at least ``threshold``; without ``movers``
    the moving classes are not obstacles (:func:`obstacle_classes`)."""
    logits = perception.logits(state, points, point_mask, occupancy)
    finite = jnp.all(jnp.isfinite(logits), axis=(1, 2, 3, 4))
    classes = jnp.asarray(obstacle_classes(logits.shape[-1], movers))
    if threshold is None:
        obstacle = classes[jnp.argmax(logits, axis=-1)]
    else:
        obstacle = jnp.sum(jnp.where(classes, jax.nn.softmax(logits, axis=-1), 0.0), axis=-1) >= threshold
    return obstacle & finite[:, None, None, None], finite


def oracle_obstacles(grid: GridConfig, scene: Scene, pos: jax.Array, yaw: jax.Array, wheel_radius: float,
                     exclude_class: int | None = None) -> jax.Array:
    """(X, Y, Z) bool: the true obstacle voxels of ``grid`` placed at the robot (``pos`` (3,), ``yaw`` ()) as the
    network's grid is, by the voxel rule of generated labels (``geometry.primitives.voxel_class``), voxels of
    scene class ``exclude_class`` left out: what a perfect completion network would predict (an oracle)."""
    origin, rot = _frame(pos, yaw, wheel_radius)
    ijk = jnp.stack(jnp.meshgrid(*(jnp.arange(n) for n in grid.grid_shape), indexing="ij"), -1)
    centres = origin + (jnp.asarray(grid.origin) + (ijk + 0.5) * grid.voxel_size) @ rot.T
    cls = jax.vmap(lambda p: primitives.voxel_class(scene, p, grid.voxel_size / 2, rot))(centres.reshape(-1, 3))
    solid = (cls > 0) if exclude_class is None else (cls > 0) & (cls != exclude_class)
    return solid.reshape(grid.grid_shape)
