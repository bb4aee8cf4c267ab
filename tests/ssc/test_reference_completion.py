"""Reference completions: hand-built grids against their rules, and hidden IoU on a synthetic frame."""

import dataclasses

import numpy as np
import pytest

from omega_jax.ssc import evaluate, kitti, metrics, synth
from omega_jax.ssc import reference_completion as rc

ORIGIN, VS = (0.0, -2.0, -1.0), 0.2  # sensor at voxel (0, 10, 5) corner
SHAPE = (20, 20, 10)


def test_ground_level_and_height_classes():
    occ = np.zeros(SHAPE, bool)
    occ[:, :, 2] = True  # ground
    occ[3:5, 3:5, 2] = False
    occ[3:5, 3:5, 6] = True  # columns whose lowest voxel is higher
    assert rc.ground_level(occ) == 2 and rc.ground_level(np.zeros(SHAPE, bool)) == 0
    classes = rc.height_classes(occ)
    assert (classes[:, :, 2][occ[:, :, 2]] == rc.GROUND_CLASS).all() and (classes[3:5, 3:5, 6] == rc.ABOVE_CLASS).all()
    assert (classes[~occ] == 0).all()
    np.testing.assert_array_equal(rc.observed_only(occ) > 0, occ)


def test_ray_fill_goes_behind_the_hit_along_the_sensor_ray():
    """A voxel straight ahead of the sensor (along +x at its height) fills the voxels behind it on that axis, up to
    the depth; a voxel seen through is never filled; with no depth and no extrusion the input comes back."""
    occ = np.zeros(SHAPE, bool)
    occ[5, 10, 5] = True  # centre (1.1, 0.1, 0.1) m: the ray runs along +x within the voxel row
    pred = rc.geometric_completion(occ, depth=0.6, extrude=False, origin=ORIGIN, voxel_size=VS)
    expected = np.zeros(SHAPE, bool)
    expected[5:9, 10, 5] = True  # 0.1 m to 0.6 m beyond the centre at x = 1.1 m: voxels 5..8 (x < 1.8 m)
    np.testing.assert_array_equal(pred > 0, expected)
    free = np.zeros(SHAPE, bool)
    free[7, 10, 5] = True
    pred = rc.geometric_completion(occ, free, depth=0.6, extrude=False, origin=ORIGIN, voxel_size=VS)
    np.testing.assert_array_equal(pred > 0, expected & ~free)
    np.testing.assert_array_equal(rc.geometric_completion(occ, depth=0.0, extrude=False, origin=ORIGIN, voxel_size=VS) > 0, occ)


def test_extrusion_fills_down_to_the_ground_and_keeps_free_space():
    occ = np.zeros(SHAPE, bool)
    occ[:, :, 1] = True
    occ[12, 3, 7] = True  # something floating above the ground
    free = np.zeros(SHAPE, bool)
    free[12, 3, 4] = True
    pred = rc.geometric_completion(occ, free, depth=0.0, origin=ORIGIN, voxel_size=VS)
    expected = occ.copy()
    expected[12, 3, 1:8] = True
    expected[12, 3, 4] = False
    np.testing.assert_array_equal(pred > 0, expected)
    assert pred[12, 3, 2] == rc.GROUND_CLASS and pred[12, 3, 5] == rc.ABOVE_CLASS


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    """One synthetic voxel frame (a single scan of 64 x 1024 beams)."""
    root = tmp_path_factory.mktemp("synthetic")
    lidar = dataclasses.replace(synth.LidarConfig(), azimuths=1024)
    synth.write_dataset(root, synth.SynthConfig(sequences=1, frames=1, lidar=lidar))
    gt = kitti.sequence_dir(root, 0) / "voxels" / "000000.label"
    config = kitti.load_label_config()
    return (config.to_completion(kitti.read_voxel_labels(gt)), kitti.read_voxel_mask(gt.with_suffix(".invalid")),
            kitti.read_voxel_mask(gt.with_suffix(".bin")), *evaluate.frame_observation(gt))  # fmt: skip


def test_hidden_iou_observed_only_is_zero_and_geometric_completion_beats_it(frame):
    target, invalid, occupancy, free, observed = frame
    only = metrics.ssc_scores(metrics.hidden_confusion(rc.observed_only(occupancy), target, observed, invalid))
    assert only["iou"] == 0.0 and only["miou"] == 0.0
    assert metrics.ssc_scores(metrics.ssc_confusion(rc.observed_only(occupancy), target, invalid))["iou"] > 0.2
    pred = rc.geometric_completion(occupancy, free)
    assert (pred[occupancy] > 0).all() and not (pred[free & ~occupancy] > 0).any()
    geometric = metrics.ssc_scores(metrics.hidden_confusion(pred, target, observed, invalid))
    assert geometric["iou"] > 0.05 and geometric["miou"] > 0.0
    truth = metrics.ssc_scores(metrics.hidden_confusion(np.where(target == 255, 0, target), target, observed, invalid))
    assert truth["iou"] == 1.0
