"""Synthetic SemanticKITTI: ray casting against a marching reference, rasterisation, layout, invariants, speed."""

import dataclasses
import time

import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.ssc import data, kitti, synth


@pytest.fixture(scope="module")
def config():
    return kitti.load_label_config()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """The issue's target size, 2 sequences x 10 scans at the default 64 x 2048 rays, plus one test sequence."""
    root = tmp_path_factory.mktemp("synthetic")
    start = time.perf_counter()
    synth.write_dataset(root, synth.SynthConfig(sequences=2, frames=10))
    seconds = time.perf_counter() - start
    synth.write_dataset(root, synth.SynthConfig(sequences=0, frames=6, test_sequences=1))
    return root, seconds


def test_two_by_ten_frames_under_a_minute(dataset):
    _, seconds = dataset
    assert seconds < 60.0, f"2 x 10 frames took {seconds:.1f} s"


def test_layout_and_exact_sizes(dataset):
    root, _ = dataset
    for seq in ("00", "08"):
        d = root / "sequences" / seq
        scans = sorted((d / "velodyne").glob("*.bin"))
        assert [p.stem for p in scans] == [f"{k:06d}" for k in range(10)]
        assert [p.stem for p in sorted((d / "labels").glob("*.label"))] == [p.stem for p in scans]
        assert sorted(p.name for p in (d / "voxels").iterdir()) == sorted(
            f"{k:06d}.{ext}" for k in (0, 5) for ext in ("bin", "label", "invalid", "occluded")
        )
        for p in (d / "voxels").iterdir():
            assert p.stat().st_size == (kitti.VOXEL_LABEL_BYTES if p.suffix == ".label" else kitti.MASK_BYTES)
        for scan in scans:
            n = scan.stat().st_size // 16
            assert scan.stat().st_size == 16 * n and (d / "labels" / f"{scan.stem}.label").stat().st_size == 4 * n
        assert len((d / "poses.txt").read_text().splitlines()) == 10
        assert (d / "calib.txt").read_text().splitlines()[-1] == "Tr: 1 0 0 0 0 1 0 0 0 0 1 0"
    test_dir = root / "sequences" / "11"
    assert sorted(p.name for p in (test_dir / "voxels").iterdir()) == ["000000.bin", "000005.bin"]
    assert not (test_dir / "labels").exists()
    assert not list((root / "sequences").glob(".*")), "partial folders left behind"


def test_files_validate_through_the_pipeline(dataset, config):
    root, _ = dataset
    train, valid = data.index_split(root, "train", config), data.index_split(root, "valid", config)
    test = data.index_split(root, "test", config)
    assert [(f.sequence, f.frame) for f in train + valid + test] == [(0, 0), (0, 5), (8, 0), (8, 5), (11, 0), (11, 5)]
    for frame in train + valid:
        sample = data.load_sample(frame, config)
        count = int(sample["point_mask"].sum())
        assert 30_000 < count < 100_000
        classes = set(np.unique(sample["label"]).tolist())
        assert {0, 9, 11, 13, 17, 255} <= classes <= set(range(20)) | {255}
        assert set(np.unique(sample["point_labels"][:count]).tolist()) <= set(range(1, 20))
    for frame in test:
        assert set(data.load_sample(frame, config)) == {"points", "point_mask", "occupancy", "sequence", "frame"}
    # A submission for the synthetic test sequence passes the validator.
    sub = root.parent / "submission"
    for frame in test:
        kitti.write_prediction(sub, frame.sequence, frame.frame, np.zeros(kitti.GRID_SHAPE, np.uint8), config)
    assert kitti.validate_submission(sub, root, config) == 2


def test_voxel_invariants_and_occluded_structure(dataset, config):
    root, _ = dataset
    for frame in data.index_split(root, "train", config) + data.index_split(root, "valid", config):
        occupancy = kitti.read_voxel_mask(frame.occupancy)
        raw = kitti.read_voxel_labels(frame.voxel_labels)
        invalid = kitti.read_voxel_mask(frame.invalid)
        occluded = kitti.read_voxel_mask(frame.occupancy.with_suffix(".occluded"))
        points = kitti.read_scan(frame.scan)
        np.testing.assert_array_equal(occupancy, data.voxelize_points(points))
        assert not (occupancy & (raw == 0)).any(), "scan occupancy must lie inside the complete scene"
        assert not (occupancy & invalid).any() and occluded[occupancy].all()  # as in the real data
        valid_occupied = (raw > 0) & ~invalid
        hidden = valid_occupied & ~occupancy
        # What completion learns: labelled, evaluable structure that this scan did not see.
        assert hidden.sum() > occupancy.sum()
        assert occluded[hidden].mean() > 0.5
        assert 0.3 < invalid.mean() < 0.97
        # Points carry the label of the voxel they fall in (up to range noise at surfaces).
        semantic, instance = kitti.split_point_labels(kitti.read_point_labels(frame.point_labels, len(points)))
        idx = np.floor((points[:, :3] - np.asarray(data.KITTI_ORIGIN)) / 0.2).astype(int)
        inside = ((idx >= 0) & (idx < kitti.GRID_SHAPE)).all(1)
        agree = raw[tuple(idx[inside].T)] == semantic[inside]
        assert agree.mean() > 0.9
        cars = semantic == synth.CAR
        assert cars.any() and (instance[cars] > 0).all() and (instance[semantic == synth.ROAD] == 0).all()


def test_deterministic_for_a_seed(tmp_path):
    small = synth.SynthConfig(sequences=1, frames=1, lidar=dataclasses.replace(synth.LidarConfig(), azimuths=256))
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    synth.write_dataset(a, small)
    synth.write_dataset(b, small)
    synth.write_dataset(c, dataclasses.replace(small, seed=1))
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 9
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    assert (a / files[-1]).read_bytes() != (c / files[-1]).read_bytes()
    with pytest.raises(FileExistsError, match="already exist; pass overwrite=True"):
        synth.write_dataset(a, small)
    synth.write_dataset(a, dataclasses.replace(small, seed=1), overwrite=True)
    assert all((a / f).read_bytes() == (c / f).read_bytes() for f in files)


def march(origin, direction, scene, step=1e-3, max_t=30.0):
    """First sample along the ray that lies inside a primitive: an independent, brute-force reference."""
    t = np.arange(step, max_t, step)[:, None]
    p = origin + t * direction
    inside = np.zeros(len(t), bool)
    for lo_hi in scene["boxes"]:
        inside |= ((p >= lo_hi[:3]) & (p <= lo_hi[3:])).all(1)
    for cx, cy, r, z0, z1 in scene["cylinders"]:
        inside |= ((p[:, 0] - cx) ** 2 + (p[:, 1] - cy) ** 2 <= r * r) & (p[:, 2] >= z0) & (p[:, 2] <= z1)
    for cx, cy, cz, r in scene["spheres"]:
        inside |= ((p - [cx, cy, cz]) ** 2).sum(1) <= r * r
    return t[np.argmax(inside), 0] if inside.any() else np.inf


def test_ray_casting_matches_marching_reference():
    rng = np.random.default_rng(0)
    scene = {
        "boxes": np.array([[4, -1, -1, 6, 1, 1], [-8, -8, -1.8, 8, 8, -1.5], [2, 3, -1, 3, 5, 2]], np.float32),
        "cylinders": np.array([[0, -4, 0.3, -1.5, 2.0], [-5, 0, 0.5, -1.5, 0.5]], np.float32),
        "spheres": np.array([[-3, 3, 0, 1.0], [5, -5, 1, 1.5]], np.float32),
    }
    dirs = rng.normal(size=(64, 3))
    dirs[:, 2] = np.abs(dirs[:, 2]) * -0.3
    dirs[:8] = [[1, 0, 0], [0, -1, 0], [-1, 0, 0], [0, 0, -1], [-1, 0, 0.3], [0.5, 0.7, 0], [0, -1, 0.2], [1, -1, 0]]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origin = np.zeros(3)
    t, index = synth.cast_rays(jnp.zeros(3), jnp.asarray(dirs, jnp.float32), *(jnp.asarray(scene[k]) for k in scene),
                               max_range=30.0, chunk=64)  # fmt: skip
    t, index = np.asarray(t), np.asarray(index)
    ref = np.array([march(origin, d, scene) for d in dirs])
    assert np.isfinite(ref).sum() > 40
    np.testing.assert_array_equal(np.isfinite(t), np.isfinite(ref))
    np.testing.assert_allclose(t[np.isfinite(t)], ref[np.isfinite(ref)], atol=2e-3)
    assert t[0] == pytest.approx(4.0) and index[0] == 0  # straight at the first box
    assert t[1] == pytest.approx(3.7, abs=1e-5) and index[1] == 3  # side of the first cylinder
    assert t[2] == pytest.approx(4.5, abs=1e-5) and index[2] == 4
    assert t[3] == pytest.approx(1.5, abs=1e-5) and index[3] == 1  # the floor slab


def test_rasterize_brackets_sampled_occupancy():
    scene_builder = synth.SceneBuilder()
    scene_builder.add("box", (0.33, 0.1, 0.05, 1.07, 0.5, 0.9), synth.CAR, 0)
    scene_builder.add("cylinder", (1.5, 1.0, 0.25, 0.1, 1.3), synth.POLE, 1)
    scene_builder.add("sphere", (0.6, 1.3, 0.7, 0.45), synth.VEGETATION, 2)
    scene = scene_builder.build()
    shape, vs = (12, 12, 8), 0.2
    grid = synth.rasterize(scene, np.zeros(3), shape, vs)
    # Sample each voxel densely (including its faces): a voxel with a sample inside a primitive must be painted,
    # and a painted voxel must come within one sample spacing of the primitive.
    s = np.linspace(0, vs, 9)
    offsets = np.stack(np.meshgrid(s, s, s, indexing="ij"), -1).reshape(-1, 3)
    labels = (synth.CAR, synth.POLE, synth.VEGETATION)
    for (x, y, z), value in np.ndenumerate(grid):
        p = np.array([x, y, z]) * vs + offsets
        box = ((p >= scene.boxes[0, :3]) & (p <= scene.boxes[0, 3:])).all(1).any()
        cx, cy, r, z0, z1 = scene.cylinders[0]
        cyl = (((p[:, 0] - cx) ** 2 + (p[:, 1] - cy) ** 2 <= r * r) & (p[:, 2] >= z0) & (p[:, 2] <= z1)).any()
        sph = (((p - scene.spheres[0, :3]) ** 2).sum(1) <= scene.spheres[0, 3] ** 2).any()
        hits = [lab for lab, h in zip(labels, (box, cyl, sph)) if h]
        if hits:
            assert value == hits[-1], (x, y, z)  # the highest-order primitive paints last
        if value:
            grown = np.array([x, y, z]) * vs + np.stack(np.meshgrid(*[np.linspace(-0.03, vs + 0.03, 11)] * 3, indexing="ij"), -1).reshape(-1, 3)
            outside = np.maximum(np.maximum(scene.boxes[0, :3] - grown, grown - scene.boxes[0, 3:]), 0)
            near_box = ((outside**2).sum(1) <= 0.03**2).any()
            near_cyl = ((np.hypot(grown[:, 0] - cx, grown[:, 1] - cy) <= r + 0.03) & (grown[:, 2] >= z0 - 0.03)
                        & (grown[:, 2] <= z1 + 0.03)).any()  # fmt: skip
            near_sph = (np.linalg.norm(grown - scene.spheres[0, :3], axis=1) <= scene.spheres[0, 3] + 0.03).any()
            assert near_box or near_cyl or near_sph, (x, y, z)
    assert {int(v) for v in np.unique(grid)} == {0, *labels}


def test_seen_through_stops_at_a_wall():
    lidar = dataclasses.replace(synth.LidarConfig(), beams=16, azimuths=360, fov_up=10.0, fov_down=-10.0)
    dirs = synth.ray_directions(lidar)
    assert dirs.shape == (16 * 360, 3) and np.allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-6)
    # A wall at x = 10 m seen along +x: the range image holds 10 / cos(angle) there, nothing elsewhere.
    forward = dirs[:, 0] > 0.3
    image = np.where(forward, 10.0 / np.maximum(dirs[:, 0], 1e-6), 0.0).reshape(16, 360).astype(np.float32)
    free = np.asarray(synth.seen_through(jnp.zeros(3), jnp.asarray(image), jnp.asarray([-20.0, -1.0, -0.2]), (200, 10, 2),
                                         0.2, lidar))  # fmt: skip
    x_centre = -20.0 + (np.arange(200) + 0.5) * 0.2
    assert free[(x_centre > 1.0) & (x_centre < 9.7)].all()
    assert not free[x_centre > 9.95].any()
    assert not free[x_centre < -0.5].any()  # no return behind: no free-space information


def test_cli(tmp_path, capsys):
    small = synth.SynthConfig(sequences=1, frames=1, lidar=dataclasses.replace(synth.LidarConfig(), azimuths=256))
    synth.main(synth.Args(out=tmp_path, config=small))
    assert "wrote 1 sequences x 1 scans" in capsys.readouterr().out
    assert kitti.read_voxel_mask(tmp_path / "sequences/00/voxels/000000.bin").any()
