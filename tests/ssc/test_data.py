"""Data pipeline: split index, cropping, voxelization (also on the real scans), samples, flips, grain batches."""

import dataclasses
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from omega_jax.ssc import data, kitti, synth

MINI = Path(os.environ.get("OMEGA_KITTI_MINI", Path(__file__).resolve().parents[3] / "shared/data/semantickitti_mini"))
needs_mini = pytest.mark.skipif(not (MINI / "sequences/08").is_dir(), reason=f"real sample not found at {MINI}")


@pytest.fixture(scope="module")
def config():
    return kitti.load_label_config()


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """Synthetic 00 (train) and 08 (valid) with two voxel frames each, and test sequence 11."""
    path = tmp_path_factory.mktemp("synthetic")
    lidar = dataclasses.replace(synth.LidarConfig(), azimuths=512)
    synth.write_dataset(path, synth.SynthConfig(sequences=2, frames=6, test_sequences=1, lidar=lidar))
    return path


def reference_voxelize(points, origin, voxel_size, shape):
    """Per point, per axis: the bin whose edges bracket the coordinate (np.searchsorted on explicit edges)."""
    grid = np.zeros(shape, bool)
    edges = [origin[a] + voxel_size * np.arange(shape[a] + 1) for a in range(3)]
    for p in points:
        idx = [np.searchsorted(edges[a], p[a], side="right") - 1 for a in range(3)]
        if all(0 <= i < n for i, n in zip(idx, shape)):
            grid[tuple(idx)] = True
    return grid


def test_voxelize_matches_reference():
    rng = np.random.default_rng(0)
    origin, shape, vs = (1.0, -2.0, -0.5), (10, 12, 6), 0.25
    points = rng.uniform([0.5, -2.5, -1.0], [4.0, 1.5, 1.5], size=(400, 3))
    points = np.concatenate([points, [[1.0, -2.0, -0.5], [3.4999, 0.9999, 0.9999], [3.5, 0.0, 0.0]]])
    ours = data.voxelize_points(np.c_[points, np.zeros(len(points))], origin=origin, voxel_size=vs, shape=shape)
    np.testing.assert_array_equal(ours, reference_voxelize(points, origin, vs, shape))
    assert ours[0, 0, 0] and ours[-1, -1, -1]


def test_crop_uses_the_margin():
    inside = [0.5, 0.0, 0.0]
    points = np.array([inside, [1e-5, 0, 0], [2e-4, 0, 0], [51.2 - 5e-5, 0, 0], [1, -25.6, 0], [1, 0, 4.3999], [1, 0, -2.0001]])
    np.testing.assert_array_equal(data.crop_mask(points), [True, False, True, False, False, True, False])


def test_voxel_indices_at_scales():
    rng = np.random.default_rng(1)
    points = rng.uniform([0.01, -25.5, -1.99], [51.1, 25.5, 4.39], size=(2000, 3))
    base = data.voxel_indices(points)
    np.testing.assert_array_equal(base, np.floor((points - [0, -25.6, -2]) / 0.2))
    for scale in (2, 4, 8):
        np.testing.assert_array_equal(data.voxel_indices(points, scale), base // scale)
    half = data.voxel_indices(points, 0.5)
    assert half.max(0).tolist() <= [511, 511, 63] and (half // 2 == base).all()
    six = data.voxel_indices(points, 6)  # 42 x 42 x 5 cells of 51.2/42 m: not a whole number of voxels
    assert six.max(0).tolist() <= [41, 41, 4]


@needs_mini
@pytest.mark.parametrize("frame", ["000000", "000005", "001000"])
def test_voxelizing_real_scans_reproduces_their_voxels(frame):
    seq = MINI / "sequences/08"
    points = kitti.read_scan(seq / "velodyne" / f"{frame}.bin")
    target = kitti.read_voxel_mask(seq / "voxels" / f"{frame}.bin")
    # These files predate the v1.1 fix of the one-voxel upward shift: their grid starts at z = -2.2 m.
    ours = data.voxelize_points(points, origin=(0.0, -25.6, -2.2))
    iou = (ours & target).sum() / (ours | target).sum()
    assert iou >= 0.9, f"IoU {iou:.3f}"
    documented = data.voxelize_points(points)
    assert (documented & target).sum() / (documented | target).sum() < 0.5


@needs_mini
def test_real_sample_lacks_voxel_labels(config):
    # The sample ships no voxels/*.label: indexing it as a labelled split must say so, naming the file.
    with pytest.raises(FileNotFoundError, match=r"voxel frame .*08/voxels/000000.bin has no voxel labels file .*000000.label"):
        data.index_split(MINI, "valid", config)


def test_index_by_split(root, config):
    train = data.index_split(root, "train", config)
    assert [(f.sequence, f.frame) for f in train] == [(0, 0), (0, 5)]
    f = train[1]
    assert f.scan == root / "sequences/00/velodyne/000005.bin" and f.voxel_labels.name == "000005.label"
    assert f.point_labels == root / "sequences/00/labels/000005.label" and f.invalid.suffix == ".invalid"
    test = data.index_split(root, "test", config)
    assert [(t.sequence, t.frame, t.voxel_labels, t.point_labels) for t in test] == [(11, 0, None, None), (11, 5, None, None)]
    assert [g.frame for g in data.index_split(root, "train", config, frame_stride=1)] == [0, 5]
    assert data.index_split(root / "sequences" / "..", "valid", config)[0].sequence == 8
    with pytest.raises(ValueError, match="split must be one of"):
        data.index_split(root, "val", config)


def test_index_errors(root, config, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(root / "sequences/08", broken / "sequences/08")
    (broken / "sequences/08/labels/000005.label").unlink()
    with pytest.raises(FileNotFoundError, match=r"voxel frame .*000005.bin has no point labels file .*000005.label"):
        data.index_split(broken, "valid", config)
    (broken / "sequences/08/velodyne/000000.bin").unlink()
    with pytest.raises(FileNotFoundError, match=r"voxel frame .*08/voxels/000000.bin has no scan file .*velodyne/000000.bin"):
        data.index_split(broken, "valid", config)
    with pytest.raises(FileNotFoundError, match=r"none of the train sequences .* is present"):
        data.index_split(broken, "train", config)
    with pytest.raises(FileNotFoundError, match="no 'sequences' folder"):
        data.index_split(tmp_path / "nowhere", "train", config)


def test_sample_contents(root, config):
    frame = data.index_split(root, "valid", config)[0]
    sample = data.load_sample(frame, config)
    cap = data.DataConfig().max_points
    shapes = {k: (v.shape, v.dtype.name) for k, v in sample.items()}
    assert shapes == {
        "points": ((cap, 4), "float32"), "point_mask": ((cap,), "bool"), "occupancy": ((256, 256, 32), "uint8"),
        "sequence": ((), "int32"), "frame": ((), "int32"), "point_labels": ((cap,), "uint8"),
        "label": ((256, 256, 32), "uint8"), "label_1_2": ((128, 128, 16), "uint8"),
        "label_1_4": ((64, 64, 8), "uint8"), "label_1_8": ((32, 32, 4), "uint8"),
    }  # fmt: skip
    scan = kitti.read_scan(frame.scan)
    keep = data.crop_mask(scan)
    n = int(sample["point_mask"].sum())
    assert n == keep.sum() and sample["point_mask"][:n].all()
    np.testing.assert_array_equal(sample["points"][:n], scan[keep])
    assert not sample["points"][n:].any() and (sample["point_labels"][n:] == 255).all()
    semantic, _ = kitti.split_point_labels(kitti.read_point_labels(frame.point_labels))
    np.testing.assert_array_equal(sample["point_labels"][:n], config.to_learning(semantic[keep]))
    invalid = kitti.read_voxel_mask(frame.invalid)
    assert (sample["label"][invalid] == 255).all()
    np.testing.assert_array_equal(sample["label"][~invalid], config.to_completion(kitti.read_voxel_labels(frame.voxel_labels))[~invalid])
    np.testing.assert_array_equal(sample["label_1_4"], kitti.downsample_labels(sample["label"], 4))
    np.testing.assert_array_equal(sample["occupancy"], kitti.read_voxel_mask(frame.occupancy))
    with pytest.raises(ValueError, match=rf"{frame.scan}: {n} points inside the grid exceed DataConfig.max_points=1000"):
        data.load_sample(frame, config, data.DataConfig(max_points=1000))


def test_crop_is_the_sub_box_of_the_full_sample(root, config):
    frame = data.index_split(root, "valid", config)[0]
    full = data.load_sample(frame, config)
    crop = data.DataConfig(crop_offset=(16, 64, 8), crop_shape=(64, 128, 16))
    sample = data.load_sample(frame, config, crop)
    box = (slice(16, 80), slice(64, 192), slice(8, 24))
    for key in ("occupancy", "label"):
        np.testing.assert_array_equal(sample[key], full[key][box])
    for f in (2, 4, 8):  # the coarse labels of the crop are the crop of the coarse labels (aligned offsets)
        np.testing.assert_array_equal(sample[f"label_1_{f}"], full[f"label_1_{f}"][tuple(slice(b.start // f, b.stop // f) for b in box)])
    np.testing.assert_allclose(crop.box_origin, (3.2, -12.8, -0.4))
    pts, n = full["points"][full["point_mask"]], int(sample["point_mask"].sum())
    inside = ((pts[:, :3] > np.asarray(crop.box_origin) + 1e-4) & (pts[:, :3] < crop.upper - 1e-4)).all(1)
    assert 0 < n == inside.sum() < len(pts)
    np.testing.assert_array_equal(sample["points"][:n], pts[inside])
    flipped = data.flip_sample(sample, True, False, crop)  # the mirror is the crop box's
    assert (flipped["points"][:n, 0] > crop.box_origin[0]).all() and (flipped["points"][:n, 0] < crop.upper[0]).all()
    with pytest.raises(ValueError, match="must be a multiple of 8"):
        data.DataConfig(crop_offset=(4, 0, 0), crop_shape=(64, 64, 16))
    with pytest.raises(ValueError, match="leaves the grid"):
        data.DataConfig(crop_offset=(224, 0, 0), crop_shape=(64, 64, 16))


def test_bad_inputs_name_the_file(root, config, tmp_path):
    frame = data.index_split(root, "valid", config)[0]
    labels = tmp_path / "bad.label"
    raw = kitti.read_voxel_labels(frame.voxel_labels)
    raw[3, 4, 5] = 77
    kitti.write_voxel_labels(labels, raw)
    with pytest.raises(ValueError, match=rf"{labels}: unknown raw label id\(s\) \[77\] in 1 entries"):
        data.load_sample(dataclasses.replace(frame, voxel_labels=labels), config)
    scan = tmp_path / "short.bin"
    scan.write_bytes(frame.scan.read_bytes()[:-8])
    with pytest.raises(ValueError, match=f"{scan}: truncated scan file"):
        data.load_sample(dataclasses.replace(frame, scan=scan), config)
    point_labels = tmp_path / "short.label"
    point_labels.write_bytes(frame.point_labels.read_bytes()[:-4])
    with pytest.raises(ValueError, match=f"{point_labels}: truncated point label file: expected"):
        data.load_sample(dataclasses.replace(frame, point_labels=point_labels), config)


def test_flips_are_consistent(root, config):
    sample = data.load_sample(data.index_split(root, "train", config)[1], config)
    n = int(sample["point_mask"].sum())
    for fx, fy in [(True, False), (False, True), (True, True)]:
        flipped = data.flip_sample(sample, fx, fy)
        back = data.flip_sample(flipped, fx, fy)
        for key in sample:
            np.testing.assert_allclose(back[key], sample[key], atol=1e-5)
        axes = tuple(a for a, on in ((0, fx), (1, fy)) if on)
        for key in ("occupancy", "label", "label_1_2", "label_1_8"):
            np.testing.assert_array_equal(flipped[key], np.flip(sample[key], axes))
        # Points follow the grid: voxelizing the flipped points is the flipped voxelization (off voxel faces).
        pts = sample["points"][:n]
        frac = (pts[:, :3] - np.asarray(data.KITTI_ORIGIN)) / 0.2 % 1
        off_face = ((frac > 1e-3) & (frac < 1 - 1e-3)).all(1)
        np.testing.assert_array_equal(data.voxelize_points(flipped["points"][:n][off_face]),
                                      np.flip(data.voxelize_points(pts[off_face]), axes))  # fmt: skip
        np.testing.assert_array_equal(flipped["point_labels"], sample["point_labels"])
        assert not flipped["points"][n:].any()


def test_augment_flip_frequencies_and_shuffle():
    cap, n = 12, 9
    sample = {
        "points": np.zeros((cap, 4), np.float32), "point_mask": np.arange(cap) < n,
        "point_labels": np.r_[np.arange(1, n + 1), [255] * (cap - n)].astype(np.uint8),
        "label": np.arange(256 * 2 * 2, dtype=np.int64).reshape(256, 2, 2) % 20,
    }  # fmt: skip
    sample["points"][:n, 0] = np.arange(n) + 0.5
    sample["points"][:n, 1] = np.arange(n) - 4.0
    rng = np.random.default_rng(0)
    kinds = []
    for _ in range(800):
        out = data.augment(sample, rng)
        pts, lab = out["points"][:n], out["point_labels"][:n]
        kinds.append((bool(out["points"][:n, 0].min() > 40), bool((out["label"][:, 0] != sample["label"][:, 0]).any()
                                                                  or (out["label"] != sample["label"]).any())))  # fmt: skip
        # Each point keeps its own label through the shuffle; padding stays at the end.
        original = np.rint(np.where(pts[:, 0] > 40, 51.2 - pts[:, 0], pts[:, 0]) - 0.5).astype(int)
        np.testing.assert_array_equal(lab, original + 1)
        assert (out["point_labels"][n:] == 255).all()
    flip_x = np.array([k[0] for k in kinds])
    assert abs(flip_x.mean() - 0.5) < 0.06
    flip_y_only = np.array([not k[0] and k[1] for k in kinds])  # y-flips of the label grid (axis 1 of size 2)
    assert abs(flip_y_only.mean() - 0.25) < 0.05
    a, b = data.augment(sample, np.random.default_rng(5)), data.augment(sample, np.random.default_rng(5))
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_grain_batches_are_static_and_deterministic(root, config):
    frames = data.index_split(root, "train", config) + data.index_split(root, "valid", config)
    cfg = data.DataConfig(max_points=60_000)
    ds = data.make_dataset(frames, config, cfg, batch_size=2, train=True, seed=3)
    assert len(ds) == 2
    batches = [ds[i] for i in range(len(ds))]
    for batch in batches:
        assert batch["points"].shape == (2, 60_000, 4) and batch["label_1_8"].shape == (2, 32, 32, 4)
        assert batch["occupancy"].dtype == np.uint8
    ds_again = data.make_dataset(frames, config, cfg, batch_size=2, train=True, seed=3)
    again = [ds_again[i] for i in range(len(ds_again))]
    assert all(np.array_equal(batches[i][k], again[i][k]) for i in range(2) for k in batches[i])
    order = sorted((int(s), int(f)) for b in batches for s, f in zip(b["sequence"], b["frame"]))
    assert order == [(0, 0), (0, 5), (8, 0), (8, 5)]
    two = data.make_dataset(frames, config, cfg, batch_size=1, train=True, seed=3, epochs=2)
    seen = [(int(two[i]["sequence"][0]), int(two[i]["frame"][0])) for i in range(len(two))]
    assert len(seen) == 8 and sorted(seen[:4]) == sorted(seen[4:]) == order and seen[:4] != seen[4:]
    plain = data.make_dataset(frames, config, cfg, batch_size=3, train=False)
    assert len(plain) == 1 and plain[0]["frame"].tolist() == [0, 5, 0]
    np.testing.assert_array_equal(plain[0]["label"][0], data.load_sample(frames[0], config, cfg)["label"])
