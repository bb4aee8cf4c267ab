"""Scores a folder of SSC predictions against a SemanticKITTI split, as semantic-kitti-api evaluate_completion.py.

``python -m omega_jax.ssc.evaluate --dataset ROOT --predictions DIR --split valid`` reads every
``ROOT/sequences/XX/voxels/NNNNNN.label`` of the split with its ``.invalid``, and
``DIR/sequences/XX/predictions/NNNNNN.label`` (raw uint16 ids), maps both through the completion lookup and
prints the official per-class table; ``--output DIR`` also writes the official ``scores.txt``.

Beside them it prints the hidden IoU and mIoU: the same scores over the valid voxels the frame's input did not
observe (:func:`omega_jax.ssc.metrics.input_observation`: seen through or hit by ``velodyne/NNNNNN.bin``, or
occupied in ``voxels/NNNNNN.bin``; the voxelized input alone where the scan is absent). ``--no-hidden`` skips
them; ``--grid-origin`` is the grid's lower corner in the LiDAR frame that places the scan (v1.0 data: z = -2.2);
``--observation occluded`` takes the observed voxels from the dataset's own ``voxels/*.occluded`` instead (the
simulator's depth-camera exports, whose ``.occluded`` follows the camera's rays).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Literal

import numpy as np
import tyro
import yaml

from omega_jax.ssc import kitti, metrics
from omega_jax.ssc.data import KITTI_ORIGIN

__all__ = ["OBSERVATIONS", "evaluate_predictions", "format_report", "frame_observation", "ground_truth_files", "main",
           "scores_txt"]


def ground_truth_files(dataset: str | os.PathLike, split: str, config: kitti.LabelConfig) -> list[tuple[int, Path]]:
    """(sequence, voxels/NNNNNN.label) of every ground-truth frame of the split's sequences, sorted."""
    files, dataset = [], kitti.dataset_root(dataset)
    for seq in config.split[split]:
        voxel_dir = kitti.sequence_dir(dataset, seq) / "voxels"
        if not voxel_dir.is_dir():
            raise FileNotFoundError(f"{voxel_dir}: missing; the {split} split needs sequence {seq:02d}")
        files += [(seq, p) for p in sorted(voxel_dir.glob("*.label"))]
    if not files:
        raise FileNotFoundError(f"{dataset}: no voxels/*.label ground truth in the {split} split (the test split has none)")
    return files


OBSERVATIONS = ("scan", "occluded")


def frame_observation(gt: Path, origin: tuple[float, float, float] = KITTI_ORIGIN,
                      observation: str = "scan") -> tuple[np.ndarray, np.ndarray]:
    """(free, observed) bool grids of the input of the frame whose ``voxels/NNNNNN.label`` is ``gt``.

    observation "scan": by :func:`metrics.input_observation` from ``velodyne/NNNNNN.bin`` and ``voxels/NNNNNN.bin``
    (either may be absent, not both; ``origin`` m is the grid's lower corner in the LiDAR frame). "occluded": from
    the dataset's own ``voxels/NNNNNN.occluded`` (the voxels the frame's scan did not see through, its hits
    included): free = not occluded and not in ``voxels/NNNNNN.bin``, observed = not occluded or in it. This is
    exact for data whose ``.occluded`` was traced along the sensor's own rays, as the simulator's export does for
    its depth camera, which the LiDAR lattice of "scan" does not model."""
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {OBSERVATIONS}, got {observation!r}")
    scan = gt.parent.parent / "velodyne" / f"{gt.stem}.bin"
    occupancy_path = gt.with_suffix(".bin")
    if observation == "occluded":
        occluded_path = gt.with_suffix(".occluded")
        for path in (occluded_path, occupancy_path):
            if not path.is_file():
                raise FileNotFoundError(f"{path}: missing; observation 'occluded' reads it")
        occupancy = kitti.read_voxel_mask(occupancy_path)
        seen = ~kitti.read_voxel_mask(occluded_path)
        return seen & ~occupancy, seen | occupancy
    points = kitti.read_scan(scan) if scan.is_file() else None
    occupancy = kitti.read_voxel_mask(occupancy_path) if occupancy_path.is_file() else None
    if points is None and occupancy is None:
        raise FileNotFoundError(f"{gt}: neither {scan} nor {occupancy_path} exists, so the input is unknown")
    return metrics.input_observation(points, occupancy, origin=origin)


def evaluate_predictions(
    dataset: str | os.PathLike, predictions: str | os.PathLike, split: str, config: kitti.LabelConfig,
    hidden: bool = False, origin: tuple[float, float, float] = KITTI_ORIGIN, observation: str = "scan",
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """int64 (20, 20) confusion (rows = prediction) over every ground-truth frame; missing predictions raise.

    hidden: return (confusion, hidden confusion), the latter over the voxels each frame's input did not observe
    (:func:`frame_observation` with the grid's lower corner ``origin`` m and ``observation``).
    """
    files = ground_truth_files(dataset, split, config)
    pairs = [(gt, kitti.prediction_path(predictions, seq, gt.stem)) for seq, gt in files]
    missing = [str(p) for _, p in pairs if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"{len(missing)} prediction file(s) missing, e.g. {', '.join(missing[:5])}")
    confusion = np.zeros((config.num_classes, config.num_classes), np.int64)
    hidden_confusion = np.zeros_like(confusion)
    for gt, pred_path in pairs:
        target = config.to_completion(kitti.read_voxel_labels(gt), source=str(gt))
        invalid = kitti.read_voxel_mask(gt.with_suffix(".invalid"))
        pred = config.to_completion(kitti.read_voxel_labels(pred_path), source=str(pred_path))
        if (pred == kitti.IGNORE).any():
            ids = np.unique(kitti.read_voxel_labels(pred_path)[pred == kitti.IGNORE])
            raise ValueError(f"{pred_path}: raw ids {ids.tolist()} map to no class; predict learning_map_inv ids")
        confusion += np.asarray(metrics.ssc_confusion(pred, target, invalid, num_classes=config.num_classes))
        if hidden:
            _, observed = frame_observation(gt, origin, observation)
            hidden_confusion += np.asarray(
                metrics.hidden_confusion(pred, target, observed, invalid, num_classes=config.num_classes))
    return (confusion, hidden_confusion) if hidden else confusion


def format_report(scores: dict, config: kitti.LabelConfig, hidden: dict | None = None) -> str:
    """The result block that evaluate_completion.py prints, then (given ``hidden``, :func:`metrics.ssc_scores` of
    the hidden confusion) the hidden IoU and mIoU."""
    lines = ["Validation set:", f"IoU avg {scores['miou']:.3f}"]
    for c in range(1, config.num_classes):
        lines.append(f"IoU class {c} [{config.class_names[c]}] = {scores['class_iou'][c]:.3f}")
    lines += [
        f"Precision =\t{np.round(scores['precision'] * 100, 2)}",
        f"Recall =\t{np.round(scores['recall'] * 100, 2)}",
        f"IoU Cmpltn =\t{np.round(scores['iou'] * 100, 2)}",
        f"mIoU SSC =\t{np.round(scores['miou'] * 100, 2)}",
    ]
    if hidden is not None:
        lines += [
            "Hidden (voxels the input did not observe):",
            f"IoU Cmpltn hidden =\t{np.round(hidden['iou'] * 100, 2)}",
            f"mIoU SSC hidden =\t{np.round(hidden['miou'] * 100, 2)}",
        ]
    return "\n".join(lines)


def scores_txt(scores: dict, config: kitti.LabelConfig) -> str:
    """The YAML that evaluate_completion.py writes to scores.txt (iou_completion, iou_mean, iou_<class>), plus
    iou_completion_hidden and iou_mean_hidden when ``scores`` holds ``"hidden"``."""
    results = {"iou_completion": scores["iou"], "iou_mean": scores["miou"]}
    results |= {f"iou_{config.class_names[c]}": float(scores["class_iou"][c]) for c in range(1, config.num_classes)}
    if "hidden" in scores:
        results |= {"iou_completion_hidden": scores["hidden"]["iou"], "iou_mean_hidden": scores["hidden"]["miou"]}
    return yaml.dump(results, default_flow_style=False)


@dataclasses.dataclass(frozen=True)
class Args:
    """Score SSC predictions (sequences/XX/predictions/NNNNNN.label) against a SemanticKITTI split."""

    dataset: Path
    """dataset root holding sequences/XX/voxels"""
    predictions: Path | None = None
    """prediction root holding sequences/XX/predictions (default: the dataset root)"""
    split: Literal["train", "valid", "test"] = "valid"
    datacfg: Path | None = None
    """label config yaml (default: the copy shipped with omega_jax)"""
    output: Path | None = None
    """folder for scores.txt (not written when omitted)"""
    hidden: bool = True
    """also score the voxels each frame's input did not observe (reads the scans)"""
    grid_origin: tuple[float, float, float] = KITTI_ORIGIN
    """metres, the grid's lower corner in the LiDAR frame, for the hidden voxels (v1.0 data: 0 -25.6 -2.2)"""
    observation: Literal["scan", "occluded"] = "scan"
    """what the input observed: "scan", traced from the scan on a LiDAR lattice; "occluded", the dataset's own
    voxels/*.occluded (the simulator's camera exports)"""


def main(args: Args) -> dict:
    """Prints the report; returns :func:`metrics.ssc_scores`, with the hidden scores under ``"hidden"``."""
    config = kitti.load_label_config(args.datacfg)
    result = evaluate_predictions(args.dataset, args.predictions or args.dataset, args.split, config,
                                  hidden=args.hidden, origin=args.grid_origin, observation=args.observation)  # fmt: skip
    confusion, hidden_confusion = result if args.hidden else (result, None)
    scores = metrics.ssc_scores(confusion)
    if hidden_confusion is not None:
        scores["hidden"] = metrics.ssc_scores(hidden_confusion)
    print(format_report(scores, config, scores.get("hidden")))
    if args.output is not None:
        kitti.write_atomic(Path(args.output) / "scores.txt", scores_txt(scores, config).encode())
    return scores


if __name__ == "__main__":
    main(tyro.cli(Args))
