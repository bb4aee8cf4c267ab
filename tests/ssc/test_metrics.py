"""Official SSC metrics (hand-computed and numpy references) and the evaluation CLI on a synthetic split."""

import dataclasses
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.ssc import evaluate, kitti, metrics, synth


def reference_confusion(pred, target, invalid, num_classes=20):
    """evaluate_completion.py + np_ioueval: mask GT 255 and invalid, then np.add.at over (pred, target)."""
    keep = (target != 255) & (invalid == 0)
    conf = np.zeros((num_classes, num_classes), np.int64)
    np.add.at(conf, (pred[keep], target[keep]), 1)
    return conf


def reference_scores(conf):
    eps = np.finfo(np.float32).eps
    tp = np.diag(conf)
    iou = tp / (tp + (conf.sum(1) - tp) + (conf.sum(0) - tp) + 1e-15)
    return {
        "precision": conf[1:, 1:].sum() / (conf[1:, :].sum() + eps),
        "recall": conf[1:, 1:].sum() / (conf[:, 1:].sum() + eps),
        "iou": conf[1:, 1:].sum() / (conf.sum() - conf[0, 0]),
        "miou": iou[1:].mean(),
        "class_iou": iou,
    }


def test_hand_computed_confusion():
    pred = jnp.array([0, 1, 1, 2, 2, 0, 1, 2])
    target = jnp.array([0, 1, 2, 2, 255, 1, 1, 0])
    invalid = jnp.array([0, 0, 0, 0, 0, 0, 1, 0], bool)
    conf = np.asarray(metrics.ssc_confusion(pred, target, invalid, num_classes=3))
    # Kept pairs (pred, target): (0,0) (1,1) (1,2) (2,2) (0,1) (2,0); (2,255) is ignored, (1,1) at 6 invalid.
    expected = np.array([[1, 1, 0], [0, 1, 1], [1, 0, 1]])
    np.testing.assert_array_equal(conf, expected)
    np.testing.assert_array_equal(metrics.ssc_confusion(pred, target, num_classes=3), expected + [[0, 0, 0], [0, 1, 0], [0, 0, 0]])
    scores = metrics.ssc_scores(expected)
    # Occupied = classes 1, 2. TP_occ = conf[1:,1:] = 3; predicted occupied = 4; GT occupied = 4; IoU den = 6 - 1.
    assert scores["precision"] == pytest.approx(3 / 4)
    assert scores["recall"] == pytest.approx(3 / 4)
    assert scores["iou"] == pytest.approx(3 / 5)
    # Class 1: TP 1, FP 1, FN 1 -> 1/3; class 2: TP 1, FP 1, FN 1 -> 1/3; class 0: TP 1, FP 1, FN 1.
    np.testing.assert_allclose(scores["class_iou"], [1 / 3, 1 / 3, 1 / 3])
    assert scores["miou"] == pytest.approx(1 / 3)


def test_matches_numpy_reference_on_random_volumes():
    rng = np.random.default_rng(0)
    shape = (2, 32, 32, 8)
    target = rng.integers(0, 20, shape)
    target[rng.random(shape) < 0.1] = 255
    pred = np.where(rng.random(shape) < 0.6, np.where(target == 255, 0, target), rng.integers(0, 20, shape))
    invalid = rng.random(shape) < 0.2
    conf = np.asarray(metrics.ssc_confusion(pred, target, invalid))
    ref = reference_confusion(pred, target, invalid)
    np.testing.assert_array_equal(conf, ref)
    ours, theirs = metrics.ssc_scores(conf), reference_scores(ref)
    for key in ("iou", "precision", "recall", "miou"):
        assert ours[key] == pytest.approx(theirs[key], rel=1e-12)
    np.testing.assert_allclose(ours["class_iou"], theirs["class_iou"], rtol=1e-12)
    # Accumulating over batches gives the whole set's matrix.
    halves = sum(np.asarray(metrics.ssc_confusion(pred[i], target[i], invalid[i])) for i in range(2))
    np.testing.assert_array_equal(halves, conf)


def test_perfect_empty_and_masked_predictions():
    rng = np.random.default_rng(1)
    target = rng.integers(0, 20, (16, 16, 8))
    target.reshape(-1)[:20] = np.arange(20)  # every class present
    perfect = metrics.ssc_scores(metrics.ssc_confusion(target, target))
    assert perfect["iou"] == 1.0  # precision and recall carry the official float32-eps in the denominator
    assert perfect["precision"] == pytest.approx(1.0, abs=1e-9) and perfect["recall"] == pytest.approx(1.0, abs=1e-9)
    assert perfect["miou"] == pytest.approx(1.0)
    np.testing.assert_allclose(perfect["class_iou"], 1.0)

    empty = metrics.ssc_scores(metrics.ssc_confusion(np.zeros_like(target), target))
    assert empty["iou"] == 0.0 and empty["precision"] == 0.0 and empty["recall"] == 0.0 and empty["miou"] == 0.0

    invalid = rng.random(target.shape) < 0.3
    pred = np.where(rng.random(target.shape) < 0.5, target, rng.integers(0, 20, target.shape))
    altered = np.where(invalid, rng.integers(0, 20, target.shape), pred)
    assert (altered != pred).any()
    np.testing.assert_array_equal(metrics.ssc_confusion(pred, target, invalid), metrics.ssc_confusion(altered, target, invalid))


def test_absent_classes_count_as_zero_in_miou():
    target = np.array([0, 1, 1, 9])
    scores = metrics.ssc_scores(metrics.ssc_confusion(target, target))
    assert scores["miou"] == pytest.approx(2 / 19)  # classes 1 and 9 perfect, 17 absent classes at 0


def test_confusion_is_jittable_and_int32():
    conf = jax.jit(metrics.ssc_confusion)(jnp.zeros((2, 4, 4, 2), jnp.int32), jnp.zeros((2, 4, 4, 2), jnp.uint8))
    assert conf.dtype == jnp.int32 and conf.shape == (20, 20) and int(conf[0, 0]) == 64


@pytest.fixture(scope="module")
def split_dataset(tmp_path_factory):
    """Synthetic sequences 00 (train) and 08 (valid), two voxel frames each."""
    root = tmp_path_factory.mktemp("synthetic")
    lidar = dataclasses.replace(synth.LidarConfig(), azimuths=512)
    synth.write_dataset(root, synth.SynthConfig(sequences=2, frames=6, lidar=lidar))
    return root


def write_predictions(dataset, out, config, corrupt):
    """Copies the valid split's ground truth as predictions, corrupting a known set of voxels."""
    for seq, gt in evaluate.ground_truth_files(dataset, "valid", config):
        classes = config.to_completion(kitti.read_voxel_labels(gt))
        classes = np.where(classes == 255, 0, classes)
        kitti.write_prediction(out, seq, gt.stem, corrupt(classes), config)


def test_cli_scores_match_direct_computation(split_dataset, tmp_path, capsys):
    config = kitti.load_label_config()
    rng = np.random.default_rng(2)
    write_predictions(split_dataset, tmp_path, config, lambda c: np.where(rng.random(c.shape) < 0.01, 13, c))
    scores = evaluate.main(evaluate.Args(dataset=split_dataset, predictions=tmp_path, split="valid", output=tmp_path))
    expected = np.zeros((20, 20), np.int64)
    for seq, gt in evaluate.ground_truth_files(split_dataset, "valid", config):
        target = config.to_completion(kitti.read_voxel_labels(gt))
        invalid = kitti.read_voxel_mask(gt.with_suffix(".invalid"))
        pred = config.to_learning(kitti.read_voxel_labels(kitti.prediction_path(tmp_path, seq, gt.stem)))
        expected += reference_confusion(pred, target, invalid)
    ref = reference_scores(expected)
    assert scores["iou"] == pytest.approx(ref["iou"]) and scores["miou"] == pytest.approx(ref["miou"])
    assert 0.5 < scores["iou"] < 1.0
    out = capsys.readouterr().out
    assert f"IoU Cmpltn =\t{np.round(ref['iou'] * 100, 2)}" in out
    assert "IoU class 13 [building] = " in out and out.startswith("Validation set:\nIoU avg ")
    txt = (tmp_path / "scores.txt").read_text()
    assert f"iou_completion: {scores['iou']}" in txt and "iou_traffic-sign:" in txt


def test_cli_reports_missing_and_ignore_predictions(split_dataset, tmp_path):
    config = kitti.load_label_config()
    with pytest.raises(FileNotFoundError, match="prediction file.* missing, e.g. .*sequences/08/predictions/000000.label"):
        evaluate.evaluate_predictions(split_dataset, tmp_path, "valid", config)
    write_predictions(split_dataset, tmp_path, config, lambda c: c)
    gt = evaluate.ground_truth_files(split_dataset, "valid", config)[0][1]
    raw = kitti.read_voxel_labels(gt)
    raw[0, 0, 0] = 52  # other-structure: a raw id that maps to no class
    kitti.write_voxel_labels(kitti.prediction_path(tmp_path, 8, gt.stem), raw)
    with pytest.raises(ValueError, match=r"raw ids \[52\] map to no class"):
        evaluate.evaluate_predictions(split_dataset, tmp_path, "valid", config)
    with pytest.raises(FileNotFoundError, match="no voxels/\\*.label ground truth in the test split|sequences/11"):
        evaluate.evaluate_predictions(split_dataset, tmp_path, "test", config)


def test_hidden_confusion_matches_a_brute_force_loop():
    rng = np.random.default_rng(5)
    shape = (6, 5, 4)
    target = rng.integers(0, 20, shape)
    target[rng.random(shape) < 0.1] = 255
    pred = rng.integers(0, 20, shape)
    invalid, observed = rng.random(shape) < 0.2, rng.random(shape) < 0.5
    expected = np.zeros((20, 20), np.int64)
    for idx in np.ndindex(*shape):
        if target[idx] != 255 and not invalid[idx] and not observed[idx]:
            expected[pred[idx], target[idx]] += 1
    assert 20 < expected.sum() < np.prod(shape) // 2
    np.testing.assert_array_equal(metrics.hidden_confusion(pred, target, observed, invalid), expected)
    unmasked = expected.copy()
    for idx in np.ndindex(*shape):
        if target[idx] != 255 and invalid[idx] and not observed[idx]:
            unmasked[pred[idx], target[idx]] += 1
    np.testing.assert_array_equal(metrics.hidden_confusion(pred, target, observed), unmasked)


def test_hidden_scores_of_the_ground_truth_are_one():
    rng = np.random.default_rng(6)
    target = rng.integers(0, 20, (16, 16, 8))
    target[rng.random(target.shape) < 0.05] = 255
    observed = rng.random(target.shape) < 0.5
    target[~observed & (np.arange(target.size).reshape(target.shape) % 97 < 20)] = 7  # some class everywhere
    target.reshape(-1)[np.flatnonzero(~observed)[:20]] = np.arange(20)  # every class hidden somewhere
    scores = metrics.ssc_scores(metrics.hidden_confusion(np.where(target == 255, 0, target), target, observed))
    assert scores["iou"] == 1.0 and scores["miou"] == pytest.approx(1.0)


def test_cli_prints_hidden_scores(split_dataset, tmp_path, capsys):
    """The ground truth itself scores hidden IoU and mIoU 1; a corrupted copy scores what a numpy reference over
    the valid unobserved voxels gives."""
    config = kitti.load_label_config()
    write_predictions(split_dataset, tmp_path, config, lambda c: c)
    scores = evaluate.main(evaluate.Args(dataset=split_dataset, predictions=tmp_path, split="valid", output=tmp_path))
    assert scores["hidden"]["iou"] == 1.0
    # Classes absent from the valid split's hidden voxels score 0, as in the official mIoU.
    present = np.asarray(evaluate.evaluate_predictions(split_dataset, tmp_path, "valid", config, hidden=True)[1]).sum(0)
    assert scores["hidden"]["class_iou"][present > 0] == pytest.approx(1.0)
    out = capsys.readouterr().out
    assert "Hidden (voxels the input did not observe):\nIoU Cmpltn hidden =\t100.0\nmIoU SSC hidden =\t" in out
    assert "iou_completion_hidden: 1.0" in (tmp_path / "scores.txt").read_text()

    rng = np.random.default_rng(7)
    write_predictions(split_dataset, tmp_path, config, lambda c: np.where(rng.random(c.shape) < 0.05, 13, c))
    full, hidden = evaluate.evaluate_predictions(split_dataset, tmp_path, "valid", config, hidden=True)
    expected = np.zeros((20, 20), np.int64)
    for seq, gt in evaluate.ground_truth_files(split_dataset, "valid", config):
        target = config.to_completion(kitti.read_voxel_labels(gt))
        invalid = kitti.read_voxel_mask(gt.with_suffix(".invalid"))
        pred = config.to_learning(kitti.read_voxel_labels(kitti.prediction_path(tmp_path, seq, gt.stem)))
        _, observed = evaluate.frame_observation(gt)
        assert observed[kitti.read_voxel_mask(gt.with_suffix(".bin"))].all()
        assert 0.5 < observed[~invalid].mean() < 0.9
        expected += reference_confusion(pred, target, invalid | observed)
    np.testing.assert_array_equal(hidden, expected)
    assert 0 < hidden[1:, 1:].sum() < full[1:, 1:].sum()
    assert metrics.ssc_scores(hidden)["iou"] < 1.0


def test_hidden_scores_from_the_datasets_occluded_files(split_dataset, tmp_path):
    """observation "occluded": the observed voxels are those not in ``.occluded`` or in the input occupancy, and
    the hidden confusion is the numpy reference's over the others."""
    config = kitti.load_label_config()
    rng = np.random.default_rng(3)
    write_predictions(split_dataset, tmp_path, config, lambda c: np.where(rng.random(c.shape) < 0.05, 13, c))
    _, hidden = evaluate.evaluate_predictions(split_dataset, tmp_path, "valid", config, hidden=True,
                                              observation="occluded")
    expected = np.zeros((20, 20), np.int64)
    for seq, gt in evaluate.ground_truth_files(split_dataset, "valid", config):
        occupancy = kitti.read_voxel_mask(gt.with_suffix(".bin"))
        occluded = kitti.read_voxel_mask(gt.with_suffix(".occluded"))
        free, observed = evaluate.frame_observation(gt, observation="occluded")
        np.testing.assert_array_equal(observed, ~occluded | occupancy)
        assert not (free & occupancy).any() and (free | occupancy == observed).all()
        target = config.to_completion(kitti.read_voxel_labels(gt))
        invalid = kitti.read_voxel_mask(gt.with_suffix(".invalid"))
        pred = config.to_learning(kitti.read_voxel_labels(kitti.prediction_path(tmp_path, seq, gt.stem)))
        expected += reference_confusion(pred, target, invalid | observed)
    np.testing.assert_array_equal(hidden, expected)
    assert 0 < hidden[1:, 1:].sum()
    with pytest.raises(ValueError, match="observation"):
        evaluate.frame_observation(gt, observation="lidar")


MINI = Path(os.environ.get("OMEGA_KITTI_MINI", Path(__file__).resolve().parents[3] / "shared/data/semantickitti_mini"))
MINI = MINI / "sequences" / "08"


@pytest.mark.skipif(not (MINI / "voxels" / "000000.bin").is_file(), reason="real SemanticKITTI sample absent")
def test_input_observation_places_the_real_scan_in_the_grid():
    """The real scan at the v1.0 grid origin (z = -2.2 m) sees through few of its own voxelized occupied voxels;
    placed one voxel off (z = -2.0 m), through most of them. The voxelized input alone hides more."""
    gt = MINI / "voxels" / "000000.label"
    occupancy = kitti.read_voxel_mask(gt.with_suffix(".bin"))
    invalid = kitti.read_voxel_mask(gt.with_suffix(".invalid"))
    free, observed = evaluate.frame_observation(gt, (0.0, -25.6, -2.2))
    assert (free & occupancy).sum() < 0.3 * occupancy.sum() and observed[occupancy].all()
    shifted, _ = evaluate.frame_observation(gt, (0.0, -25.6, -2.0))
    assert (shifted & occupancy).sum() > 0.5 * occupancy.sum()
    _, from_voxels = metrics.input_observation(None, occupancy, origin=(0.0, -25.6, -2.2))
    assert 0.5 < (~observed)[~invalid].mean() < (~from_voxels)[~invalid].mean() < 0.95
