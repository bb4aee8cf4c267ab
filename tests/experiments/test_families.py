"""Problem families (experiments.families): KITTI cuts of synthetic voxel files (ssc.synth's street scenes
rasterised) start at the road, have free start and goal cells after inflation and are seeded; the real mini
SemanticKITTI voxels when present; recorded problems chosen by label; the family dispatcher's errors name the
argument."""

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from omega_jax.experiments import families
from omega_jax.experiments.families import FamilyConfig, kitti_problems, load_family
from omega_jax.experiments.problems import random_problems, save_problems
from omega_jax.ssc import kitti, synth
from omega_jax.ssc.data import KITTI_ORIGIN, VOXEL_SIZE

MINI = Path("/work/shared/data/semantickitti_mini")


@pytest.fixture(scope="module")
def voxel_root(tmp_path_factory):
    """Two synthetic voxel frames: synth's street scenes rasterised to the SemanticKITTI grid."""
    root = tmp_path_factory.mktemp("kitti")
    for k in range(2):
        scene = synth.make_scene(np.random.default_rng(k), length=51.2, ground=-1.73)
        mask = synth.rasterize(scene, np.asarray(KITTI_ORIGIN), kitti.GRID_SHAPE, VOXEL_SIZE) != 0
        kitti.write_voxel_mask(root / "sequences" / "00" / "voxels" / f"{k:06d}.bin", mask)
    return root


def _check(problems):
    assert problems.occupancy.shape[1:] == (64, 64, 16)
    np.testing.assert_allclose(problems.resolution, 0.1)
    for i in range(len(problems)):
        inflated = families._dilate(problems.occupancy[i], 1)
        for p in (problems.start[i], problems.goal[i]):
            assert p[2] == pytest.approx(0.05)
            assert not inflated[tuple(np.floor(p / 0.1).astype(int))]
        assert problems.start[i][0] < 0.8 and problems.goal[i][0] > 6.4 - 0.8


def test_kitti_cuts_of_synthetic_voxels(voxel_root):
    problems = kitti_problems(voxel_root, 6, seed=2)
    _check(problems)
    # The road is the floor: most of layer 0 is free, and the cut keeps some obstacles.
    assert problems.occupancy[:, :, :, 0].mean() < 0.5 and problems.occupancy.any()
    again = kitti_problems(voxel_root, 6, seed=2)
    np.testing.assert_array_equal(again.occupancy, problems.occupancy)
    np.testing.assert_array_equal(again.start, problems.start)


def test_ground_layer_is_the_most_common_top_of_the_lowest_occupied_run():
    block = np.zeros((4, 4, 8), bool)
    block[:, :, :2] = True  # road up to layer 1
    block[0, 0, :5] = True  # a kerb
    block[1, 1, 4] = True  # something floating, above the road
    assert families._ground_layer(block, 0.5) == 2
    assert families._ground_layer(np.zeros((4, 4, 8), bool), 0.5) is None


@pytest.mark.skipif(not (MINI / "sequences").exists(), reason="no SemanticKITTI mini sample")
def test_kitti_cuts_of_the_real_mini_sample():
    _check(kitti_problems(MINI, 8, seed=0))


def test_recorded_families_choose_problems_by_label(tmp_path):
    p = random_problems(0, 4)
    labels = np.array(["omega|static", "agr|static", "omega|static", "omega|dynamic"])
    save_problems(tmp_path / "p.npz", dataclasses.replace(p, labels=labels))
    family = FamilyConfig(kind="recorded", count=0, path=str(tmp_path / "p.npz"), label="omega|static")
    chosen = load_family(family)
    np.testing.assert_array_equal(chosen.occupancy, p.occupancy[[0, 2]])
    assert len(load_family(dataclasses.replace(family, count=1))) == 1
    with pytest.raises(ValueError, match=re.escape("has labels agr|static, omega|dynamic, omega|static")):
        load_family(dataclasses.replace(family, label="esdf|static"))


def test_family_errors_name_the_argument(tmp_path, voxel_root):
    with pytest.raises(FileNotFoundError, match="no voxels/"):
        kitti_problems(tmp_path, 2)
    with pytest.raises(ValueError, match="--family.path"):
        load_family(FamilyConfig(kind="recorded"))
    with pytest.raises(ValueError, match="--family.count"):
        load_family(FamilyConfig(count=-1))
    with pytest.raises(ValueError, match="only 0 of 2 cuts"):
        kitti_problems(voxel_root, 2, min_ground=1.1, attempts=2)
    save_problems(tmp_path / "p.npz", random_problems(0, 3))
    assert len(load_family(FamilyConfig(kind="recorded", count=2, path=str(tmp_path / "p.npz")))) == 2
    with pytest.raises(ValueError, match=re.escape("--family.label 'omega|static': ") + ".*p.npz has no labels"):
        load_family(FamilyConfig(kind="recorded", path=str(tmp_path / "p.npz"), label="omega|static"))
    with pytest.raises(ValueError, match="only recorded families have labels"):
        load_family(FamilyConfig(label="omega|static"))
    assert len(load_family(FamilyConfig(kind="kitti", count=2, path=str(voxel_root)))) == 2
