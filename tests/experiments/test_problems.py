"""Generated problem sets (experiments.problems): the fields are seeded and solvable on the floor (the container and
its file: tests/planning/test_problem_sets.py)."""

import numpy as np

from omega_jax.experiments.problems import random_problems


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
