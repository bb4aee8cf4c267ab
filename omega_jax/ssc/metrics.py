"""Official SemanticKITTI semantic scene completion metrics (semantic-kitti-api evaluate_completion.py), and the
same scores over the voxels the input did not observe.

Classes are learning-map ids 0..19 (0 = empty); ground truth 255 and invalid voxels are masked out. The confusion
matrix is 20 x 20, rows = prediction, columns = ground truth, with no ignored class.

**Hidden** voxels (:func:`input_observation`, :func:`hidden_confusion`): the voxels of the grid that the input scan
neither saw through nor hit (occluded, and out of the sensor's view), under the project's one occlusion rule
(:func:`omega_jax.geometry.visibility.observe`: the range image as a z-buffer). The scan's points, in the LiDAR
frame with the sensor at its origin, are cast into a range image on :data:`INPUT_LIDAR`'s lattice (each cell keeps
its nearest point; a cell without a point sees nothing through, as a beam without a return); a voxel is seen
through when its centre plus half a voxel is nearer than its cell's range, hit when it holds a point, and every
voxel occupied in the voxelized input (``voxels/*.bin``) is observed. When only the voxelized input is at hand,
the centres of its occupied voxels are the points (a coarser z-buffer at range, so more is hidden). Hidden IoU and
mIoU are :func:`ssc_scores` of :func:`hidden_confusion`: the official formulas over the valid hidden voxels.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.geometry import raycast, visibility
from omega_jax.ssc import kitti
from omega_jax.ssc.data import KITTI_ORIGIN, VOXEL_SIZE

__all__ = ["EPSILON", "INPUT_LIDAR", "hidden_confusion", "input_observation", "ssc_confusion", "ssc_scores"]

# evaluate_completion.py adds float32 machine epsilon to the precision and recall denominators.
EPSILON = float(np.finfo(np.float32).eps)

# The range image lattice of the hidden metric: rows every 0.5 degrees from +3 to -25 (the HDL-64E's beams span
# +2 to -24.8 degrees, 1/3 to 1/2 degree apart, so every row holds returns) and 512 columns of 0.70 degrees (about
# four returns per cell of a 10 Hz scan, so a scan of 512 columns or more leaves no cell empty for want of
# beams). A cell is the z-buffer's resolution: each keeps its nearest point.
INPUT_LIDAR = raycast.Lidar(n_azimuth=512, n_elevation=57, elevation_deg=(3.0, -25.0), max_range=120.0,
                            offset=(0.0, 0.0, 0.0), cull_k=None, sector_k=None)  # fmt: skip


@functools.partial(jax.jit, static_argnames="num_classes")
def ssc_confusion(pred: jax.Array, target: jax.Array, invalid: jax.Array | None = None, num_classes: int = 20) -> jax.Array:
    """int32 (C, C) confusion counts, rows = prediction, columns = target.

    pred, target: integer arrays of one shape (e.g. (B, X, Y, Z)) in 0..C-1; target 255 (or any value outside
    0..C-1) is ignored, and so are voxels where ``invalid`` (bool, same shape) is set. Predictions outside 0..C-1
    are not counted. Sum the matrices of several calls (in int64 on the host beyond 2^31 voxels) to accumulate.
    """
    pred = jnp.asarray(pred).astype(jnp.int32).reshape(-1)
    target = jnp.asarray(target).astype(jnp.int32).reshape(-1)
    keep = (target >= 0) & (target < num_classes) & (pred >= 0) & (pred < num_classes)
    if invalid is not None:
        keep &= ~jnp.asarray(invalid, bool).reshape(-1)
    cell = jnp.where(keep, pred * num_classes + target, 0)
    counts = jnp.zeros(num_classes * num_classes, jnp.int32).at[cell].add(keep.astype(jnp.int32))
    return counts.reshape(num_classes, num_classes)


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den, 0 where den == 0 (the official script would print nan for an empty denominator)."""
    num, den = np.asarray(num, np.float64), np.asarray(den, np.float64)
    return np.divide(num, den, out=np.zeros(np.broadcast(num, den).shape), where=den != 0)


def ssc_scores(confusion: np.ndarray) -> dict[str, float | np.ndarray]:
    """Scores of a (C, C) confusion matrix (rows = prediction), as evaluate_completion.py computes them.

    iou: completion IoU = TP_occ / (sum - conf[0, 0]) with TP_occ = sum(conf[1:, 1:]); precision = TP_occ /
    (sum(conf[1:, :]) + eps); recall = TP_occ / (sum(conf[:, 1:]) + eps); class_iou float64 (C,) =
    TP / (TP + FP + FN + 1e-15); miou = mean of class_iou[1:] (classes absent from both count as 0).
    """
    conf = np.asarray(confusion, np.float64)
    tp = np.diag(conf)
    class_iou = tp / (conf.sum(axis=1) + conf.sum(axis=0) - tp + 1e-15)
    tp_occ = conf[1:, 1:].sum()
    return {
        "iou": float(_ratio(tp_occ, conf.sum() - conf[0, 0])),
        "precision": float(tp_occ / (conf[1:, :].sum() + EPSILON)),
        "recall": float(tp_occ / (conf[:, 1:].sum() + EPSILON)),
        "miou": float(class_iou[1:].mean()),
        "class_iou": class_iou,
    }


def hidden_confusion(pred: jax.Array, target: jax.Array, observed: jax.Array, invalid: jax.Array | None = None,
                     num_classes: int = 20) -> jax.Array:
    """:func:`ssc_confusion` over the hidden voxels only: int32 (C, C), rows = prediction.

    observed (bool, the shape of ``target``): the voxels the input observed (:func:`input_observation`); they are
    left out as invalid voxels are, and so are ``invalid`` ones and target 255.
    """
    observed = jnp.asarray(observed, bool)
    excluded = observed if invalid is None else observed | jnp.asarray(invalid, bool)
    return ssc_confusion(pred, target, excluded, num_classes=num_classes)


def input_observation(points: np.ndarray | None = None, occupancy: np.ndarray | None = None,
                      origin: tuple[float, float, float] = KITTI_ORIGIN, voxel_size: float = VOXEL_SIZE,
                      shape: tuple[int, int, int] = kitti.GRID_SHAPE,
                      lidar: raycast.Lidar = INPUT_LIDAR) -> tuple[np.ndarray, np.ndarray]:
    """The voxels an SSC input observed: (free, observed), both bool ``shape``; hidden = ~observed.

    points (N, >=3) m: the scan in the LiDAR frame (sensor at 0, axes of the grid), e.g. ``kitti.read_scan``;
    occupancy (bool ``shape``): the voxelized input (``voxels/*.bin``). At least one is needed; without points the
    occupied voxels' centres stand for the scan. free: voxels seen through (the z-buffer rule on ``lidar``'s
    lattice, see the module docstring); observed = free | hit by a point | occupied in ``occupancy``. The grid's
    lower corner ``origin`` m (v1.0 data such as the mini sample: z = -2.2), cubic voxels of ``voxel_size`` m.
    """
    if points is None:
        if occupancy is None:
            raise ValueError("input_observation needs the scan's points or the voxelized input")
        points = np.asarray(origin) + (np.argwhere(occupancy) + 0.5) * voxel_size
    xyz = jnp.asarray(np.asarray(points)[:, :3], jnp.float32)
    free, hit = visibility.observe_points(lidar, xyz, jnp.ones(len(xyz), bool), jnp.zeros(3), jnp.eye(3),
                                          jnp.asarray(origin, jnp.float32), tuple(shape), voxel_size)  # fmt: skip
    free, observed = np.asarray(free), np.asarray(free | hit)
    if occupancy is not None:
        observed = observed | np.asarray(occupancy, bool)
    return free, observed
