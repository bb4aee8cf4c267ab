"""Synthetic SemanticKITTI: built scenes cast against a marching reference, rasterisation, layout, invariants, speed."""

import dataclasses
import time

import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.geometry import raycast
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


def march(origin, direction, geometry, step=1e-3, max_t=30.0):
    """First sample along the ray that lies inside a primitive: an independent, brute-force reference."""
    t = np.arange(step, max_t, step)[:, None]
    p = origin + t * direction
    inside = np.zeros(len(t), bool)
    for lo_hi in geometry["box"]:
        inside |= ((p >= lo_hi[:3]) & (p <= lo_hi[3:])).all(1)
    for cx, cy, r, z0, z1 in geometry["cylinder"]:
        inside |= ((p[:, 0] - cx) ** 2 + (p[:, 1] - cy) ** 2 <= r * r) & (p[:, 2] >= z0) & (p[:, 2] <= z1)
    for cx, cy, cz, r in geometry["sphere"]:
        inside |= ((p - [cx, cy, cz]) ** 2).sum(1) <= r * r
    return t[np.argmax(inside), 0] if inside.any() else np.inf


def test_built_scenes_cast_like_a_marching_reference():
    """SceneBuilder's boxes, cylinders and spheres, cast by geometry.raycast, against the brute-force march."""
    rng = np.random.default_rng(0)
    geometry = {
        "box": [[4, -1, -1, 6, 1, 1], [-8, -8, -1.8, 8, 8, -1.5], [2, 3, -1, 3, 5, 2]],
        "cylinder": [[0, -4, 0.3, -1.5, 2.0], [-5, 0, 0.5, -1.5, 0.5]],
        "sphere": [[-3, 3, 0, 1.0], [5, -5, 1, 1.5]],
    }
    labels = {"box": (synth.CAR, synth.ROAD, synth.BUILDING), "cylinder": (synth.POLE, synth.TRUNK),
              "sphere": (synth.VEGETATION, synth.VEGETATION)}  # fmt: skip
    builder = synth.SceneBuilder()
    for kind, rows in geometry.items():
        for row, label in zip(rows, labels[kind]):
            builder.add(kind, row, label)
    scene = builder.build()
    dirs = rng.normal(size=(64, 3))
    dirs[:, 2] = np.abs(dirs[:, 2]) * -0.3
    dirs[:8] = [[1, 0, 0], [0, -1, 0], [-1, 0, 0], [0, 0, -1], [-1, 0, 0.3], [0.5, 0.7, 0], [0, -1, 0.2], [1, -1, 0]]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits = raycast.cast(scene, jnp.zeros(3), jnp.asarray(dirs, jnp.float32), 30.0)
    t, cls = np.asarray(hits.dist), np.asarray(hits.cls)
    ref = np.array([march(np.zeros(3), d, geometry) for d in dirs])
    assert np.isfinite(ref).sum() > 40
    np.testing.assert_array_equal(np.isfinite(t), np.isfinite(ref))
    np.testing.assert_allclose(t[np.isfinite(t)], ref[np.isfinite(ref)], atol=2e-3)
    assert t[0] == pytest.approx(4.0) and cls[0] == synth.CAR | 1 << 16  # straight at the first box, instance 1
    assert t[1] == pytest.approx(3.7, abs=1e-5) and cls[1] == synth.POLE  # side of the first cylinder
    assert t[2] == pytest.approx(4.5, abs=1e-5) and cls[2] == synth.TRUNK
    assert t[3] == pytest.approx(1.5, abs=1e-5) and cls[3] == synth.ROAD  # the floor slab


def test_rasterize_brackets_sampled_occupancy():
    box, cylinder, sphere = (0.33, 0.1, 0.05, 1.07, 0.5, 0.9), (1.5, 1.0, 0.25, 0.1, 1.3), (0.6, 1.3, 0.7, 0.45)
    builder = synth.SceneBuilder()
    builder.add("box", box, synth.CAR)
    builder.add("cylinder", cylinder, synth.POLE)
    builder.add("sphere", sphere, synth.VEGETATION)
    scene = builder.build()
    box, sph = np.array(box), np.array(sphere)
    shape, vs = (12, 12, 8), 0.2
    grid = synth.rasterize(scene, np.zeros(3), shape, vs)
    # Sample each voxel densely (including its faces): a voxel with a sample inside a primitive must be painted,
    # and a painted voxel must come within one sample spacing of the primitive.
    s = np.linspace(0, vs, 9)
    offsets = np.stack(np.meshgrid(s, s, s, indexing="ij"), -1).reshape(-1, 3)
    labels = (synth.CAR, synth.POLE, synth.VEGETATION)
    cx, cy, r, z0, z1 = cylinder
    for (x, y, z), value in np.ndenumerate(grid):
        p = np.array([x, y, z]) * vs + offsets
        in_box = ((p >= box[:3]) & (p <= box[3:])).all(1).any()
        in_cyl = (((p[:, 0] - cx) ** 2 + (p[:, 1] - cy) ** 2 <= r * r) & (p[:, 2] >= z0) & (p[:, 2] <= z1)).any()
        in_sph = (((p - sph[:3]) ** 2).sum(1) <= sph[3] ** 2).any()
        hits = sorted((lab for lab, h in zip(labels, (in_box, in_cyl, in_sph)) if h), key=synth.PAINT_ORDER.get)
        if hits:
            assert value == hits[-1], (x, y, z)  # the highest paint order paints last
        if value:
            grown = np.array([x, y, z]) * vs + np.stack(np.meshgrid(*[np.linspace(-0.03, vs + 0.03, 11)] * 3, indexing="ij"), -1).reshape(-1, 3)
            outside = np.maximum(np.maximum(box[:3] - grown, grown - box[3:]), 0)
            near_box = ((outside**2).sum(1) <= 0.03**2).any()
            near_cyl = ((np.hypot(grown[:, 0] - cx, grown[:, 1] - cy) <= r + 0.03) & (grown[:, 2] >= z0 - 0.03)
                        & (grown[:, 2] <= z1 + 0.03)).any()  # fmt: skip
            near_sph = (np.linalg.norm(grown - sph[:3], axis=1) <= sph[3] + 0.03).any()
            assert near_box or near_cyl or near_sph, (x, y, z)
    assert {int(v) for v in np.unique(grid)} == {0, *labels}


def test_lidar_is_an_hdl64e_from_the_top_beam():
    lidar = synth.LidarConfig().sensor()
    dirs = lidar.directions()
    assert dirs.shape == (64 * 2048, 3) and np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    elevation = np.degrees(np.arcsin(dirs[:, 2])).reshape(64, 2048)
    np.testing.assert_allclose(elevation[[0, -1], 0], [2.0, -24.8], atol=1e-9)
    assert lidar.offset == (0.0, 0.0, 0.0) and lidar.sector_k is None and lidar.cull_k is None  # exact scans


def test_cli(tmp_path, capsys):
    small = synth.SynthConfig(sequences=1, frames=1, lidar=dataclasses.replace(synth.LidarConfig(), azimuths=256))
    synth.main(synth.Args(out=tmp_path, config=small))
    assert "wrote 1 sequences x 1 scans" in capsys.readouterr().out
    assert kitti.read_voxel_mask(tmp_path / "sequences/00/voxels/000000.bin").any()
