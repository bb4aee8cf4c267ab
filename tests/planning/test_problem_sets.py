"""Problem batches and their file (planning.problem_sets): a saved set reads back equal (with and without movers
and labels, after subset and concatenate), and bad sets and files raise errors naming what is wrong."""

import numpy as np
import pytest

from omega_jax.experiments.problems import random_problems
from omega_jax.planning.problem_sets import Problems, load_problems, save_problems


def test_saved_problems_read_back_equal(tmp_path):
    p = random_problems(0, 3)
    rng = np.random.default_rng(0)
    p = Problems(occupancy=p.occupancy, origin=p.origin, resolution=p.resolution, start=p.start, goal=p.goal,
                 start_vel=rng.normal(size=(3, 3)), movers=rng.normal(size=(3, 2, 5)),
                 labels=np.array(["omega|static", "agr|dynamic", "agr|static"]))
    for problems in (p, p.subset(slice(0, 2)).concatenate(p.subset([2]))):
        back = load_problems(save_problems(tmp_path / "p.npz", problems))
        np.testing.assert_array_equal(back.occupancy, problems.occupancy)
        np.testing.assert_array_equal(back.labels, problems.labels)
        for name in ("origin", "resolution", "start", "goal", "start_vel", "start_acc", "goal_vel", "movers"):
            np.testing.assert_allclose(getattr(back, name), getattr(problems, name), rtol=1e-6, atol=1e-6)
    still = load_problems(save_problems(tmp_path / "q.npz", random_problems(0, 2)))
    assert still.movers is None and still.labels is None and len(still) == 2


def test_bad_sets_and_files_raise_clear_errors(tmp_path):
    p = random_problems(0, 2)
    with pytest.raises(ValueError, match="start has 1 rows, occupancy 2"):
        Problems(occupancy=p.occupancy, origin=p.origin, resolution=p.resolution, start=p.start[:1], goal=p.goal)
    with pytest.raises(ValueError, match="labels has 1 rows, occupancy 2"):
        Problems(occupancy=p.occupancy, origin=p.origin, resolution=p.resolution, start=p.start, goal=p.goal,
                 labels=np.array(["a"]))
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="other.npz: not a problems file"):
        load_problems(tmp_path / "other.npz")
