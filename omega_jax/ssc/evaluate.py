"""Scores a folder of SSC predictions against a SemanticKITTI split, as semantic-kitti-api evaluate_completion.py.

``python -m omega_jax.ssc.evaluate --dataset ROOT --predictions DIR --split valid`` reads every
``ROOT/sequences/XX/voxels/NNNNNN.label`` of the split with its ``.invalid``, and
``DIR/sequences/XX/predictions/NNNNNN.label`` (raw uint16 ids), maps both through the completion lookup and
prints the official per-class table; ``--output DIR`` also writes the official ``scores.txt``.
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

__all__ = ["ground_truth_files", "evaluate_predictions", "format_report", "scores_txt", "main"]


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


def evaluate_predictions(
    dataset: str | os.PathLike, predictions: str | os.PathLike, split: str, config: kitti.LabelConfig
) -> np.ndarray:
    """int64 (20, 20) confusion (rows = prediction) over every ground-truth frame; missing predictions raise."""
    files = ground_truth_files(dataset, split, config)
    pairs = [(gt, kitti.prediction_path(predictions, seq, gt.stem)) for seq, gt in files]
    missing = [str(p) for _, p in pairs if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"{len(missing)} prediction file(s) missing, e.g. {', '.join(missing[:5])}")
    confusion = np.zeros((config.num_classes, config.num_classes), np.int64)
    for gt, pred_path in pairs:
        target = config.to_completion(kitti.read_voxel_labels(gt), source=str(gt))
        invalid = kitti.read_voxel_mask(gt.with_suffix(".invalid"))
        pred = config.to_completion(kitti.read_voxel_labels(pred_path), source=str(pred_path))
        if (pred == kitti.IGNORE).any():
            ids = np.unique(kitti.read_voxel_labels(pred_path)[pred == kitti.IGNORE])
            raise ValueError(f"{pred_path}: raw ids {ids.tolist()} map to no class; predict learning_map_inv ids")
        confusion += np.asarray(metrics.ssc_confusion(pred, target, invalid, num_classes=config.num_classes))
    return confusion


def format_report(scores: dict, config: kitti.LabelConfig) -> str:
    """The result block that evaluate_completion.py prints."""
    lines = ["Validation set:", f"IoU avg {scores['miou']:.3f}"]
    for c in range(1, config.num_classes):
        lines.append(f"IoU class {c} [{config.class_names[c]}] = {scores['class_iou'][c]:.3f}")
    lines += [
        f"Precision =\t{np.round(scores['precision'] * 100, 2)}",
        f"Recall =\t{np.round(scores['recall'] * 100, 2)}",
        f"IoU Cmpltn =\t{np.round(scores['iou'] * 100, 2)}",
        f"mIoU SSC =\t{np.round(scores['miou'] * 100, 2)}",
    ]
    return "\n".join(lines)


def scores_txt(scores: dict, config: kitti.LabelConfig) -> str:
    """The YAML that evaluate_completion.py writes to scores.txt (iou_completion, iou_mean, iou_<class>)."""
    results = {"iou_completion": scores["iou"], "iou_mean": scores["miou"]}
    results |= {f"iou_{config.class_names[c]}": float(scores["class_iou"][c]) for c in range(1, config.num_classes)}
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


def main(args: Args) -> dict:
    config = kitti.load_label_config(args.datacfg)
    confusion = evaluate_predictions(args.dataset, args.predictions or args.dataset, args.split, config)
    scores = metrics.ssc_scores(confusion)
    print(format_report(scores, config))
    if args.output is not None:
        kitti.write_atomic(Path(args.output) / "scores.txt", scores_txt(scores, config).encode())
    return scores


if __name__ == "__main__":
    main(tyro.cli(Args))
