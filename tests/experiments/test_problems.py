"""Problem sets (experiments.problems): the generated fields are seeded and solvable on the floor, a saved set
reads back equal (with and without movers), and bad sets and files raise errors naming what is wrong."""

import numpy as np
import pytest

from omega_jax.experiments.problems import Problems, load_problems, random_problems, save_problems


def test_generated_problems_are_seeded_and_start_and_goal_are_free_on_the_floor():
    a, b = random_problems(3, 4), random_problems(3, 4)
    for x, y in zip((a.occupancy, a.start, a.goal), (b.occupancy, b.start, b.goal)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.occupancy, random_problems(4, 4).occupancy)
    for i in range(len(a)):
        for p in (a.start[i], a.goal[i]):
            idx = np.floor(p / a.resolution[i]).astype(int)
            assert not a.occupancy[i][tuple(idx)]
    np.testing.assert_array_equal(a.start_vel, 0.0)
    assert a.movers is None


def test_saved_problems_read_back_equal(tmp_path):
    p = random_problems(0, 3)
    rng = np.random.default_rng(0)
    p = Problems(occupancy=p.occupancy, origin=p.origin, resolution=p.resolution, start=p.start, goal=p.goal,
                 start_vel=rng.normal(size=(3, 3)), movers=rng.normal(size=(3, 2, 5)))
    for problems in (p, p.subset(slice(0, 2)).concatenate(p.subset([2]))):
        back = load_problems(save_problems(tmp_path / "p.npz", problems))
        np.testing.assert_array_equal(back.occupancy, problems.occupancy)
        for name in ("origin", "resolution", "start", "goal", "start_vel", "start_acc", "goal_vel", "movers"):
            np.testing.assert_allclose(getattr(back, name), getattr(problems, name), rtol=1e-6, atol=1e-6)
    still = load_problems(save_problems(tmp_path / "q.npz", random_problems(0, 2)))
    assert still.movers is None and len(still) == 2


def test_bad_sets_and_files_raise_clear_errors(tmp_path):
    p = random_problems(0, 2)
    with pytest.raises(ValueError, match="start has 1 rows, occupancy 2"):
        Problems(occupancy=p.occupancy, origin=p.origin, resolution=p.resolution, start=p.start[:1], goal=p.goal)
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="other.npz: not a problems file"):
        load_problems(tmp_path / "other.npz")
