"""The simulator's SemanticKITTI export, read back with the data layer's readers and pipeline."""

import json

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from omega_jax.geometry import sensor_noise
from omega_jax.loop import config, sim_dataset
from omega_jax.sim import worlds
from omega_jax.ssc import data, kitti


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("simkitti")
    sim_dataset.main(["--out", str(out), "--world", "toy", "--splits", "1", "0", "0", "--frames", "2", "--azimuths", "128"])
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


# The loop's depth camera from ground and air poses, one world per split.
AIR = (0.8, 1.6)


@pytest.fixture(scope="module")
def camera_export(tmp_path_factory):
    out = tmp_path_factory.mktemp("simkitti_camera")
    sim_dataset.main(["--out", str(out), "--world", "toy", "--splits", "1", "1", "1", "--frames", "2",
                      "--sensor", "loop-camera", "--poses", "ground+air", "--air-fraction", "0.5",
                      "--air-height", *map(str, AIR), "--seed", "3"])
    return out


def _poses(path):
    rows = np.loadtxt(path, ndmin=2)
    return rows.reshape(-1, 3, 4)[:, :, :3], rows.reshape(-1, 3, 4)[:, :, 3]


def _in_frustum(camera, sensor_frame_points, slack=1e-3):
    """Whether points (..., 3) in the camera's frame lie in its field of view, widened by ``slack`` (the pose
    files' 7 digits move voxel centres on the frustum's faces to either side)."""
    x, y, z = sensor_frame_points[..., 0], sensor_frame_points[..., 1], sensor_frame_points[..., 2]
    tan_h, tan_v = np.tan(np.radians(camera.hfov_deg) / 2), np.tan(np.radians(camera.vfov_deg) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (x > -slack) & (np.abs(y) <= (tan_h + slack) * x) & (np.abs(z) <= (tan_v + slack) * x)


def test_camera_frames_see_only_the_frustum(camera_export):
    camera = config.CAMERA
    cfg = kitti.load_label_config()
    centres = sim_dataset._grid_centres_lidar().reshape(*kitti.GRID_SHAPE, 3)
    for seq in (0, 8, 11):
        root = kitti.sequence_dir(camera_export, seq)
        grid_rot, grid_pos = _poses(root / "poses.txt")
        sensor_rot, sensor_pos = _poses(root / "sensor_poses.txt")
        in_view = []  # per frame, which voxels of each frame's grid lie in its frustum
        for k in range(len(grid_pos)):
            world = centres @ grid_rot[k].T + grid_pos[k]
            in_view.append([_in_frustum(camera, (world - sensor_pos[j]) @ sensor_rot[j]) for j in range(len(grid_pos))])
        for k in range(len(grid_pos)):
            name = f"{sim_dataset.FRAME_STRIDE * k:06d}"
            points = kitti.read_scan(root / "velodyne" / f"{name}.bin")[:, :3]
            assert len(points) > 100
            world = points @ grid_rot[k].T + grid_pos[k]
            local = (world - sensor_pos[k]) @ sensor_rot[k]
            assert _in_frustum(camera, local).all()  # every return inside the camera's field of view ...
            assert np.linalg.norm(local, axis=1).max() <= camera.max_range + 1e-3  # ... and its range
            occluded = kitti.read_voxel_mask(root / "voxels" / f"{name}.occluded")
            invalid = kitti.read_voxel_mask(root / "voxels" / f"{name}.invalid")
            assert occluded[~in_view[k][k]].all()  # out of view: not seen through from the frame's own position
            # Out of every window frame's view and holding none of their returns: invalid.
            hits = np.zeros(kitti.GRID_SHAPE, bool)
            for j in range(len(grid_pos)):
                pts = kitti.read_scan(root / "velodyne" / f"{sim_dataset.FRAME_STRIDE * j:06d}.bin")[:, :3]
                pts = (pts @ grid_rot[j].T + grid_pos[j] - grid_pos[k]) @ grid_rot[k]
                hits |= data.voxelize_points(pts, data.KITTI_ORIGIN, sim_dataset.VOXEL, kitti.GRID_SHAPE)
            unseen = ~in_view[k][0] & ~in_view[k][1] & ~binary_dilation(hits)  # rounding of the poses' digits
            assert unseen.sum() > 100000 and invalid[unseen].all()
            assert (~invalid).any() and (~occluded).any()  # something in view (a wall may be near)
            labels = kitti.read_voxel_labels(root / "voxels" / f"{name}.label")
            raw = kitti.read_point_labels(root / "labels" / f"{name}.label", len(points)) & 0xFFFF
            # The grid is the loop's: anchored to the floor (0.25 m below its origin) whatever the robot's height.
            np.testing.assert_allclose(points[raw == sim_dataset.POINT_IDS[worlds.FLOOR], 2], -0.25, atol=2e-3)
            assert {40} <= set(np.unique(labels).tolist()) and cfg.to_learning(labels).max() < 20


def test_air_poses_at_the_requested_heights(camera_export):
    wheel, lift = 0.1, config.CAMERA.offset[2]
    heights = []
    for seq in (0, 8, 11):
        root = kitti.sequence_dir(camera_export, seq)
        _, grid_pos = _poses(root / "poses.txt")
        _, sensor_pos = _poses(root / "sensor_poses.txt")
        np.testing.assert_allclose(grid_pos[:, 2], wheel + lift, atol=1e-5)  # the network's grid: on the floor
        heights += list(sensor_pos[:, 2] - lift)  # the robot's centre
    heights = np.array(heights)
    ground = np.isclose(heights, wheel, atol=1e-5)
    air = (heights >= AIR[0] - 1e-5) & (heights <= AIR[1] + 1e-5)
    assert (ground | air).all() and air.any() and ground.any()


def test_splits_have_disjoint_layout_seeds_and_load(camera_export):
    doc = json.loads((camera_export / "splits.json").read_text())
    seeds = {split: set(doc["splits"][split]["layout_seeds"]) for split in sim_dataset.SPLITS}
    assert seeds == {"train": {3}, "valid": {4}, "test": {5}}
    assert [doc["splits"][s]["sequences"] for s in sim_dataset.SPLITS] == [[0], [8], [11]]
    cfg = kitti.load_label_config()
    for split, seq in (("train", 0), ("valid", 8), ("test", 11)):
        frames = data.index_split(camera_export, split, cfg)
        assert [(f.sequence, f.frame) for f in frames] == [(seq, 0), (seq, 5)]
        if split != "test":
            sample = data.load_sample(frames[0], cfg)
            assert sample["label"].shape == kitti.GRID_SHAPE and int(sample["point_mask"].sum()) > 0


def test_export_resumes_and_refuses_other_arguments(camera_export, capsys):
    before = {p: p.stat().st_mtime_ns for p in camera_export.rglob("*") if p.is_file()}
    args = ["--out", str(camera_export), "--world", "toy", "--splits", "1", "1", "1", "--frames", "2",
            "--sensor", "loop-camera", "--poses", "ground+air", "--air-fraction", "0.5",
            "--air-height", *map(str, AIR), "--seed", "3"]
    sim_dataset.main(args)  # everything written: nothing to do
    assert {p: p.stat().st_mtime_ns for p in camera_export.rglob("*") if p.is_file()} == before
    with pytest.raises(ValueError, match="--out"):
        sim_dataset.main([*args[:-1], "4"])
    assert not list(camera_export.rglob("*.tmp"))


def test_label_box_labels_and_observes_only_the_box(exported, tmp_path):
    """--label-offset / --label-shape: inside the box, the same labels and masks as the whole grid's export;
    outside it, empty, invalid and occluded; the scans unchanged."""
    offset, shape = (0, 120, 8), (16, 16, 8)  # part of the toy world's 8 x 8 m, so that some labels lie outside
    sim_dataset.main(["--out", str(tmp_path), "--world", "toy", "--splits", "1", "0", "0", "--frames", "2",
                      "--azimuths", "128", "--label-offset", *map(str, offset), "--label-shape", *map(str, shape)])
    box = tuple(slice(o, o + n) for o, n in zip(offset, shape))
    outside = np.ones(kitti.GRID_SHAPE, bool)
    outside[box] = False
    for name in ("000000", "000005"):
        full, boxed = (kitti.sequence_dir(root, 0) / "voxels" for root in (exported, tmp_path))
        labels, want = kitti.read_voxel_labels(boxed / f"{name}.label"), kitti.read_voxel_labels(full / f"{name}.label")
        np.testing.assert_array_equal(labels[box], want[box])
        assert not labels[outside].any() and want[outside].any()
        assert len(set(np.unique(labels[box]).tolist()) - {0}) >= 1  # the floor at least
        for suffix in (".invalid", ".occluded"):
            mask, want = kitti.read_voxel_mask(boxed / f"{name}{suffix}"), kitti.read_voxel_mask(full / f"{name}{suffix}")
            np.testing.assert_array_equal(mask[box], want[box])
            assert mask[outside].all()
        np.testing.assert_array_equal(kitti.read_voxel_mask(boxed / f"{name}.bin"), kitti.read_voxel_mask(full / f"{name}.bin"))
        np.testing.assert_array_equal(kitti.read_scan(boxed.parent / "velodyne" / f"{name}.bin"),
                                      kitti.read_scan(full.parent / "velodyne" / f"{name}.bin"))
    with pytest.raises(ValueError, match="--label-offset"):
        sim_dataset.ExportArgs(out=tmp_path, label_offset=(0, 240, 0), label_shape=(32, 32, 16))


def test_an_export_from_before_the_label_box_resumes(exported):
    """splits.json written without the label box's arguments reads them as their defaults."""
    path = exported / "splits.json"
    original = path.read_text()
    doc = json.loads(original)
    for key in ("label_offset", "label_shape"):
        del doc["args"][key]
    path.write_text(json.dumps(doc))
    try:
        before = {p: p.stat().st_mtime_ns for p in exported.rglob("*") if p.is_file()}
        sim_dataset.main(["--out", str(exported), "--world", "toy", "--splits", "1", "0", "0", "--frames", "2",
                          "--azimuths", "128"])  # nothing to do
        assert {p: p.stat().st_mtime_ns for p in exported.rglob("*") if p.is_file()} == before
    finally:
        path.write_text(original)


def test_bad_arguments_name_the_argument(tmp_path):
    with pytest.raises(ValueError, match="--air-fraction"):
        sim_dataset.ExportArgs(out=tmp_path, air_fraction=1.5)
    with pytest.raises(ValueError, match="--splits"):
        sim_dataset.ExportArgs(out=tmp_path, splits=(0, 0, 0))
    with pytest.raises(ValueError, match="--noise"):
        sim_dataset.ExportArgs(out=tmp_path, noise=sensor_noise.LIDAR_NOISE)


def test_noise_is_deterministic_and_changes_the_scan(tmp_path):
    """The loop's LiDAR with its noise: the same seed gives the same files, noise off gives other points."""
    def scan(out, *extra):
        sim_dataset.main(["--out", str(out), "--world", "toy", "--splits", "1", "0", "0", "--frames", "1",
                          "--sensor", "loop-lidar", "--window", "0", *extra])
        return kitti.read_scan(kitti.sequence_dir(out, 0) / "velodyne" / "000000.bin")

    noisy = ["--noise.sigma-constant", "0.03", "--noise.grazing-deg", "85", "--noise.dropout", "0.05"]
    a, b = scan(tmp_path / "a", *noisy), scan(tmp_path / "b", *noisy)
    clean = scan(tmp_path / "clean")
    np.testing.assert_array_equal(a, b)
    assert len(a) < len(clean)  # dropouts
    other = scan(tmp_path / "c", *noisy, "--noise-seed", "1")
    assert len(other) != len(a) or not np.array_equal(other, a)
