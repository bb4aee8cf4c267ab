"""SemanticKITTI format: readers/writers, bit packing, label config, label pyramid, submissions, real files."""

import os
from pathlib import Path

import numpy as np
import pytest
import yaml

from omega_jax.ssc import kitti

MINI = Path(os.environ.get("OMEGA_KITTI_MINI", Path(__file__).resolve().parents[3] / "shared/data/semantickitti_mini"))
needs_mini = pytest.mark.skipif(not (MINI / "sequences/08").is_dir(), reason=f"real sample not found at {MINI}")
SEQ08 = MINI / "sequences/08"


@pytest.fixture(scope="module")
def config():
    return kitti.load_label_config()


def reference_unpack(packed):
    """evaluate_completion.py's unpack: bit 7 of each byte first."""
    out = np.zeros(packed.size * 8, np.uint8)
    for bit in range(8):
        out[bit::8] = packed >> (7 - bit) & 1
    return out


def reference_pack(flat):
    weights = 1 << np.arange(7, -1, -1)
    return (flat.reshape(-1, 8).astype(np.int64) * weights).sum(axis=1).astype(np.uint8)


def test_bit_packing_matches_reference():
    rng = np.random.default_rng(0)
    mask = rng.random(kitti.GRID_SHAPE) < 0.3
    packed = kitti.pack_bits(mask)
    assert packed.shape == (kitti.MASK_BYTES,)
    np.testing.assert_array_equal(packed, reference_pack(mask.reshape(-1)))
    np.testing.assert_array_equal(reference_unpack(packed).astype(bool), mask.reshape(-1))
    np.testing.assert_array_equal(kitti.unpack_bits(packed), mask)
    # The first voxel (0, 0, 0) is the MSB of byte 0; voxel (0, 0, 7) its LSB.
    single = np.zeros(kitti.GRID_SHAPE, bool)
    single[0, 0, 0] = True
    single[0, 0, 7] = True
    assert kitti.pack_bits(single)[0] == 0b10000001


def test_round_trips_are_byte_exact(tmp_path):
    rng = np.random.default_rng(1)
    points = rng.normal(size=(1000, 4)).astype(np.float32)
    labels = rng.integers(0, 2**32, size=1000, dtype=np.uint64).astype(np.uint32)
    mask = rng.random(kitti.GRID_SHAPE) < 0.1
    voxel_labels = rng.integers(0, 260, size=kitti.GRID_SHAPE).astype(np.uint16)
    for write, read, value, size in [
        (kitti.write_scan, kitti.read_scan, points, 16000),
        (kitti.write_point_labels, kitti.read_point_labels, labels, 4000),
        (kitti.write_voxel_mask, kitti.read_voxel_mask, mask, kitti.MASK_BYTES),
        (kitti.write_voxel_labels, kitti.read_voxel_labels, voxel_labels, kitti.VOXEL_LABEL_BYTES),
    ]:
        path = write(tmp_path / "sub" / f"{write.__name__}.x", value)
        assert path.stat().st_size == size
        back = read(path)
        assert back.dtype == value.dtype and back.shape == value.shape
        np.testing.assert_array_equal(back, value)
        first = path.read_bytes()
        write(path, back)
        assert path.read_bytes() == first
    # The layout itself: float32 little-endian rows, uint16 C order (X, Y, Z) with z fastest.
    assert (tmp_path / "sub/write_scan.x").read_bytes()[:4] == points[0, 0].tobytes()
    raw = np.frombuffer((tmp_path / "sub/write_voxel_labels.x").read_bytes(), "<u2")
    assert raw[1 * 8192 + 2 * 32 + 3] == voxel_labels[1, 2, 3]
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == sorted(
        f"{w}.x" for w in ("write_scan", "write_point_labels", "write_voxel_mask", "write_voxel_labels")
    ), "temporary files left behind"


def test_split_point_labels():
    raw = np.array([(7 << 16) | 10, 252, (65535 << 16) | 40], np.uint32)
    semantic, instance = kitti.split_point_labels(raw)
    np.testing.assert_array_equal(semantic, [10, 252, 40])
    np.testing.assert_array_equal(instance, [7, 0, 65535])


@pytest.mark.parametrize(
    "reader, size, message",
    [
        (kitti.read_voxel_mask, kitti.MASK_BYTES - 3, f"expected {kitti.MASK_BYTES} bytes, got {kitti.MASK_BYTES - 3}"),
        (kitti.read_voxel_mask, kitti.MASK_BYTES + 1, f"expected {kitti.MASK_BYTES} bytes, got {kitti.MASK_BYTES + 1}"),
        (kitti.read_voxel_labels, 1000, f"expected {kitti.VOXEL_LABEL_BYTES} bytes, got 1000"),
        (kitti.read_scan, 16 * 5 + 6, "86 bytes is not a multiple of 16 (expected 80 or 96 bytes)"),
        (kitti.read_point_labels, 10, "10 bytes is not a multiple of 4"),
    ],
)
def test_bad_sizes_name_file_and_bytes(tmp_path, reader, size, message):
    path = tmp_path / "broken.bin"
    path.write_bytes(b"\0" * size)
    with pytest.raises(ValueError, match="truncated|oversized") as err:
        reader(path)
    assert str(path) in str(err.value) and message in str(err.value)


def test_point_labels_must_match_scan(tmp_path):
    path = kitti.write_point_labels(tmp_path / "a.label", np.zeros(5, np.uint32))
    with pytest.raises(ValueError, match="expected 24 bytes, got 20"):
        kitti.read_point_labels(path, num_points=6)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.bin: voxel mask file not found"):
        kitti.read_voxel_mask(tmp_path / "nothing.bin")


def test_non_finite_points_rejected(tmp_path):
    points = np.zeros((10, 4), np.float32)
    points[3, 1] = np.nan
    points[7, 0] = np.inf
    path = tmp_path / "scan.bin"
    path.write_bytes(points.tobytes())
    with pytest.raises(ValueError, match=r"scan.bin: 2 of 10 points are not finite \(first at row 3\)"):
        kitti.read_scan(path)
    with pytest.raises(ValueError, match="non-finite"):
        kitti.write_scan(tmp_path / "out.bin", points)
    assert not (tmp_path / "out.bin").exists()


def test_writers_check_shapes(tmp_path):
    with pytest.raises(ValueError, match=r"must have shape \(256, 256, 32\)"):
        kitti.write_voxel_mask(tmp_path / "m.bin", np.zeros((256, 256, 16), bool))
    with pytest.raises(ValueError, match="fit in uint16"):
        kitti.write_voxel_labels(tmp_path / "l.label", np.full(kitti.GRID_SHAPE, 70000))
    assert not list(tmp_path.iterdir())


def test_failed_write_keeps_old_file_and_leaves_no_temp(tmp_path, monkeypatch):
    path = kitti.write_voxel_mask(tmp_path / "m.bin", np.ones(kitti.GRID_SHAPE, bool))

    def fail(*_):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        kitti.write_voxel_mask(path, np.zeros(kitti.GRID_SHAPE, bool))
    monkeypatch.undo()
    assert kitti.read_voxel_mask(path).all()
    assert [p.name for p in tmp_path.iterdir()] == ["m.bin"]


def test_label_config_matches_yaml(config):
    with open(Path(kitti.__file__).with_name("semantic-kitti.yaml")) as f:
        raw = yaml.safe_load(f)
    assert config.num_classes == 20
    assert config.class_names[0] == "unlabeled" and config.class_names[13] == "building"
    assert config.class_names[19] == "traffic-sign"
    assert config.split["valid"] == (8,)
    assert config.split["train"] == (0, 1, 2, 3, 4, 5, 6, 7, 9, 10)
    assert config.split["test"] == tuple(range(11, 22))
    np.testing.assert_array_equal(config.class_colors_rgb[1], raw["color_map"][10][::-1])
    with pytest.raises(TypeError):
        config.learning_map[10] = 3


def test_completion_lookup_on_every_raw_id(config):
    raw = yaml.safe_load(Path(kitti.__file__).with_name("semantic-kitti.yaml").read_text())
    ids = np.array(sorted(raw["labels"]))
    expected = [0 if i == 0 else (255 if raw["learning_map"][i] == 0 else raw["learning_map"][i]) for i in ids]
    np.testing.assert_array_equal(config.to_completion(ids), expected)
    np.testing.assert_array_equal(config.to_learning(ids), [raw["learning_map"][i] for i in ids])
    # The ignore ids are exactly outlier, other-structure and other-object; raw 255 is a real class.
    assert sorted(ids[config.to_completion(ids) == 255]) == [1, 52, 99]
    assert config.to_completion(np.array([255]))[0] == 8
    assert config.completion_lut.shape == (259 + 100,)


@pytest.mark.parametrize("bad", [2, 77, 358, 359, 60000])
def test_unknown_raw_id_is_named(config, bad):
    with pytest.raises(ValueError, match=rf"frame 42: unknown raw label id\(s\) \[{bad}\] in 1 entries"):
        config.to_completion(np.array([0, 10, bad], np.uint16), source="frame 42")


def test_to_raw_inverts_learning_map(config):
    classes = np.arange(20)
    raw = config.to_raw(classes)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(config.to_learning(raw), classes)
    with pytest.raises(ValueError, match="0..19"):
        config.to_raw(np.array([20]))


def reference_majority(grid, k):
    """label_downsample.py's triple loop, verbatim in spirit."""
    out = np.zeros([n // k for n in grid.shape], np.uint8)
    for x in range(out.shape[0]):
        for y in range(out.shape[1]):
            for z in range(out.shape[2]):
                sub = grid[x * k : (x + 1) * k, y * k : (y + 1) * k, z * k : (z + 1) * k]
                unique, counts = np.unique(sub, return_counts=True)
                real = (unique != 0) & (unique != 255)
                if real.any():
                    unique, counts = unique[real], counts[real]
                elif (unique == 0).any():
                    unique, counts = unique[unique != 255], counts[unique != 255]
                out[x, y, z] = unique[np.argmax(counts)]
    return out


@pytest.mark.parametrize("factor", [2, 4, 8])
def test_downsample_matches_reference_loop(factor):
    rng = np.random.default_rng(factor)
    # Mostly empty, some ignore, a few classes, and whole blocks of 255 / of 0 to reach every branch.
    grid = rng.choice([0, 0, 0, 255, 1, 9, 9, 13, 19], size=(16, 16, 8)).astype(np.uint8)
    grid[:8, :8, :8] = 255
    grid[8:, 8:, :8] = 0
    grid[8:, :8, :8] = rng.choice([0, 255], size=(8, 8, 8))
    ours = kitti.downsample_labels(grid, factor)
    np.testing.assert_array_equal(ours, reference_majority(grid, factor))
    assert {0, 255} <= set(np.unique(ours).tolist())


def test_downsample_ties_and_errors():
    block = np.array([3, 3, 5, 5, 0, 0, 0, 255], np.uint8).reshape(2, 2, 2)
    assert kitti.downsample_labels(block, 2)[0, 0, 0] == 3  # tie between 3 and 5 -> smaller id; empty loses
    with pytest.raises(ValueError, match="do not divide evenly"):
        kitti.downsample_labels(np.zeros((6, 6, 6), np.uint8), 4)
    with pytest.raises(ValueError, match="do not divide evenly"):
        kitti.label_pyramid(np.zeros((8, 8, 8), np.uint8), (2, 3))
    with pytest.raises(ValueError, match=r"values must be 0..19 or 255, got \[20\]"):
        kitti.downsample_labels(np.full((2, 2, 2), 20, np.uint8), 2)


def test_pyramid_levels_each_pool_the_full_resolution():
    rng = np.random.default_rng(7)
    grid = rng.choice([0, 0, 0, 0, 255, 255, 3, 9, 13], size=(32, 32, 16)).astype(np.uint8)
    pyramid = kitti.label_pyramid(grid)
    assert {f: v.shape for f, v in pyramid.items()} == {2: (16, 16, 8), 4: (8, 8, 4), 8: (4, 4, 2)}
    for f, level in pyramid.items():
        np.testing.assert_array_equal(level, reference_majority(grid, f))
    # Pooling the pooled label again is not the same thing (majority of majorities): the levels do not chain.
    assert not np.array_equal(pyramid[4], reference_majority(pyramid[2], 2))


def make_test_dataset(root, config, frames=(0, 5)):
    for seq in config.split["test"]:
        for f in frames:
            kitti.write_voxel_mask(kitti.sequence_dir(root, seq) / "voxels" / f"{f:06d}.bin", np.zeros(kitti.GRID_SHAPE, bool))


def test_submission_writer_and_validator(tmp_path, config):
    dataset, sub = tmp_path / "dataset", tmp_path / "submission"
    make_test_dataset(dataset, config)
    pred = np.random.default_rng(0).integers(0, 20, kitti.GRID_SHAPE)
    for seq in config.split["test"]:
        for f in (0, 5):
            path = kitti.write_prediction(sub, seq, f, pred, config)
    assert path == sub / "sequences/21/predictions/000005.label"
    np.testing.assert_array_equal(config.to_learning(kitti.read_voxel_labels(path)), pred)
    (sub / "description.txt").write_text("method")
    assert kitti.validate_submission(sub, dataset, config) == 22

    extra = kitti.write_prediction(sub, 11, 3, pred, config)
    with pytest.raises(kitti.SubmissionError, match="unneeded files, e.g. sequences/11/predictions/000003.label"):
        kitti.validate_submission(sub, dataset, config)
    extra.unlink()
    short = sub / "sequences/12/predictions/000000.label"
    short.write_bytes(b"\0" * 100)
    with pytest.raises(kitti.SubmissionError, match="should have 2097152 labels, but found 50 labels"):
        kitti.validate_submission(sub, dataset, config)
    short.unlink()
    with pytest.raises(kitti.SubmissionError, match='"sequences/12/predictions/000000.label" is missing'):
        kitti.validate_submission(sub, dataset, config)


def test_prediction_writer_rejects_bad_classes(tmp_path, config):
    with pytest.raises(ValueError, match="0..19"):
        kitti.write_prediction(tmp_path, 11, 0, np.full(kitti.GRID_SHAPE, 25), config)
    assert not (tmp_path / "sequences/11/predictions/000000.label").exists()


@needs_mini
def test_every_real_file_reads_and_rewrites_identically(tmp_path, config):
    scans = sorted((SEQ08 / "velodyne").glob("*.bin"))
    assert len(scans) == 11
    for scan in scans:
        points = kitti.read_scan(scan)
        label_file = SEQ08 / "labels" / f"{scan.stem}.label"
        labels = kitti.read_point_labels(label_file, num_points=len(points))
        assert kitti.write_point_labels(tmp_path / "l.label", labels).read_bytes() == label_file.read_bytes()
        assert 120_000 < len(points) < 130_000
        semantic, _ = kitti.split_point_labels(labels)
        assert config.to_learning(semantic, source=str(scan)).max() <= 19
        assert kitti.write_scan(tmp_path / "s.bin", points).read_bytes() == scan.read_bytes()
    voxel_files = sorted((SEQ08 / "voxels").glob("*.bin"))
    assert len(voxel_files) == 11
    for occupancy_file in voxel_files:
        occupancy = kitti.read_voxel_mask(occupancy_file)
        invalid = kitti.read_voxel_mask(occupancy_file.with_suffix(".invalid"))
        occluded = kitti.read_voxel_mask(occupancy_file.with_suffix(".occluded"))
        assert occupancy.any() and invalid.any()
        assert not (occupancy & invalid).any() and occluded[occupancy].all()  # the README's facts
        assert kitti.write_voxel_mask(tmp_path / "m.bin", occupancy).read_bytes() == occupancy_file.read_bytes()
