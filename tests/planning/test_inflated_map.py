"""Occupancy map: inflation against a brute-force dilation, out-of-map queries, grid lookups, ground height."""

import jax.numpy as jnp
import numpy as np

from omega_jax.planning.inflated_map import grid_value, ground_height, is_occupied, make_map


def test_inflation_matches_brute_force_and_out_of_map_is_occupied():
    rng = np.random.default_rng(0)
    occ = rng.uniform(size=(12, 10, 6)) < 0.05
    for radius, half in ((0.1, 1), (0.2, 2)):
        m = make_map(occ, jnp.zeros(3), 0.1, radius, 2)
        ref = np.zeros_like(occ)
        for i, j, k in np.argwhere(occ):
            ref[max(i - half, 0) : i + half + 1, max(j - half, 0) : j + half + 1, max(k - half, 0) : k + half + 1] = True
        np.testing.assert_array_equal(np.asarray(m.occupied), ref)
    centres = (np.argwhere(np.ones(occ.shape, bool)) + 0.5) * 0.1
    np.testing.assert_array_equal(np.asarray(is_occupied(m, jnp.asarray(centres, jnp.float32))), ref.reshape(-1))
    outside = jnp.array([[-0.01, 0.5, 0.3], [0.5, 1.01, 0.3], [0.5, 0.5, -0.01], [0.5, 0.5, 0.61]])
    assert np.all(np.asarray(is_occupied(m, outside)))
    # Any grid of the map's shape, at the same voxels; the value outside is the caller's.
    other = rng.uniform(size=occ.shape) < 0.5
    got = grid_value(m, jnp.asarray(other), jnp.asarray(centres, jnp.float32), True)
    np.testing.assert_array_equal(np.asarray(got), other.reshape(-1))
    assert not np.any(np.asarray(grid_value(m, jnp.asarray(other), outside, False)))


def test_ground_height():
    occ = np.zeros((6, 6, 8), bool)
    occ[2, 2, :3] = True  # a 0.3 m box
    occ[4, 4, :] = True  # a full column
    m = make_map(occ, jnp.array([0.0, 0.0, -0.2]), 0.1, 0.0, 1)
    h = ground_height(m, jnp.array([[0.05, 0.05], [0.25, 0.25], [0.45, 0.45], [-1.0, 0.0]]))
    np.testing.assert_allclose(h, [-0.15, 0.15, 0.65, -0.15], atol=1e-6)
