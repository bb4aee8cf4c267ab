"""Official SemanticKITTI semantic scene completion metrics (semantic-kitti-api evaluate_completion.py).

Classes are learning-map ids 0..19 (0 = empty); ground truth 255 and invalid voxels are masked out. The confusion
matrix is 20 x 20, rows = prediction, columns = ground truth, with no ignored class.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["ssc_confusion", "ssc_scores", "EPSILON"]

# evaluate_completion.py adds float32 machine epsilon to the precision and recall denominators.
EPSILON = float(np.finfo(np.float32).eps)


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
