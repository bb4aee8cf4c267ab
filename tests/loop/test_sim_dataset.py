"""The simulator's SemanticKITTI export, read back with the data layer's readers and pipeline."""

import numpy as np
import pytest

from omega_jax.loop import sim_dataset
from omega_jax.sim import worlds
from omega_jax.ssc import data, kitti


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("simkitti")
    sim_dataset.main(["--out", str(out), "--world", "toy", "--sequences", "1", "--frames", "2", "--azimuths", "128"])
    return out


def test_export_is_a_valid_semantickitti_split(exported):
    cfg = kitti.load_label_config()
    frames = data.index_split(exported, "train", cfg)
    assert [f.frame for f in frames] == [0, 5]
    for f in frames:
        sample = data.load_sample(f, cfg)  # the data layer's own checks: sizes, known ids, pairing
        assert sample["label"].shape == kitti.GRID_SHAPE
        assert int(sample["point_mask"].sum()) == int(data.crop_mask(kitti.read_scan(f.scan)).sum()) > 0
        assert set(np.unique(sample["label"])) <= {0, 5, 9, 13, 14, 255}


def test_labels_agree_with_the_scan(exported):
    cfg = kitti.load_label_config()
    seen_ids = set()
    for f in data.index_split(exported, "train", cfg):
        labels = kitti.read_voxel_labels(f.voxel_labels)
        occupancy = kitti.read_voxel_mask(f.occupancy)
        invalid = kitti.read_voxel_mask(f.invalid)
        occluded = kitti.read_voxel_mask(f.occupancy.with_suffix(".occluded"))
        seen_ids |= set(np.unique(labels).tolist())
        # Every voxel a scan point falls in is part of the complete scene, but for returns on the walls' faces
        # that fall in voxels beyond the world's bounds (unlabelled).
        assert (labels[occupancy] > 0).mean() > 0.85
        # SemanticKITTI's masks (geometry.visibility): the scan's voxels are observed and occluded, and what no
        # scan of the sequence observes is occluded from the frame's own position too.
        assert occupancy.any() and not (occupancy & invalid).any() and occluded[occupancy].all()
        assert occluded[invalid].all() and not invalid.all() and not occluded.all()
        # The semantic class of each point equals that of its voxel (objects rarely share a voxel).
        points = kitti.read_scan(f.scan)
        raw = kitti.read_point_labels(f.point_labels, len(points)) & 0xFFFF
        idx = np.floor((points[:, :3] - np.asarray(data.KITTI_ORIGIN)) / sim_dataset.VOXEL).astype(int)
        inside = np.all((idx >= 0) & (idx < kitti.GRID_SHAPE), axis=1)
        voxel_cls = cfg.to_learning(labels[tuple(idx[inside].T)])
        assert (voxel_cls == cfg.to_learning(raw[inside])).mean() > 0.95
        # Ranges within the LiDAR's reach; floor returns lie 0.25 m below the sensor.
        floor = raw == sim_dataset.POINT_IDS[worlds.FLOOR]
        np.testing.assert_allclose(points[floor, 2], -0.25, atol=1e-4)
    assert {40, 50} <= seen_ids  # floor and walls appear in the complete labels


def test_poses_are_kitti_3x4_rows(exported):
    poses = np.loadtxt(kitti.sequence_dir(exported, 0) / "poses.txt")
    assert poses.shape == (2, 12)
    rot = poses[:, [0, 1, 2, 4, 5, 6, 8, 9, 10]].reshape(-1, 3, 3)
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.tile(np.eye(3), (2, 1, 1)), atol=1e-5)
    np.testing.assert_allclose(poses[:, 11], 0.25, atol=1e-5)
