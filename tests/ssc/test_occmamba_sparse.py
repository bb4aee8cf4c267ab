"""omega_jax.ssc.sparse against direct numpy / dense-convolution references on small random voxel sets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from omega_jax.ssc import sparse

GRID = (6, 5, 4)


@pytest.fixture(scope="module")
def cloud():
    """Two samples of 40 'points' on GRID with repeated voxels and a masked tail; features (2, 40, 3)."""
    rng = np.random.default_rng(0)
    coords = rng.integers(0, GRID, size=(2, 40, 3)).astype(np.int32)
    coords[:, 20:30] = coords[:, :10]  # guaranteed repeats
    mask = np.ones((2, 40), bool)
    mask[1, 33:] = False
    values = rng.normal(size=(2, 40, 3)).astype(np.float32)
    return coords, mask, values, sparse.voxelize(jnp.asarray(coords), jnp.asarray(mask), GRID)


def test_voxel_list_crosses_jit_with_a_static_grid(cloud):
    *_, voxels = cloud
    assert len(jax.tree.leaves(voxels)) == 4  # keys, coords, mask, point_row: the grid is no leaf
    pooled = jax.jit(lambda v: sparse.group_mean(v.coords.astype(jnp.float32), v, 2))(voxels)
    np.testing.assert_array_equal(pooled, sparse.group_mean(voxels.coords.astype(jnp.float32), voxels, 2))


def _keys(coords):
    return (coords[..., 0] * GRID[1] + coords[..., 1]) * GRID[2] + coords[..., 2]


def test_voxelize_lists_each_occupied_voxel_once(cloud):
    coords, mask, _, voxels = cloud
    assert voxels.capacity == 40
    for b in range(2):
        expected = np.unique(_keys(coords[b])[mask[b]])
        rows = np.asarray(voxels.mask[b])
        np.testing.assert_array_equal(np.asarray(voxels.keys[b])[rows], expected)
        assert rows.sum() == len(expected) and rows[: len(expected)].all()
        np.testing.assert_array_equal(_keys(np.asarray(voxels.coords[b])[rows]), expected)
        point_row = np.asarray(voxels.point_row[b])
        np.testing.assert_array_equal(np.asarray(voxels.keys[b])[point_row[mask[b]]], _keys(coords[b])[mask[b]])
        assert (point_row[~mask[b]] == voxels.capacity).all()


def test_scatter_max_and_mean_match_numpy(cloud):
    coords, mask, values, voxels = cloud
    vmax = np.asarray(sparse.scatter_max(jnp.asarray(values), voxels.point_row, voxels.capacity))
    vmean = np.asarray(sparse.scatter_mean(jnp.asarray(values), voxels.point_row, voxels.capacity))
    for b in range(2):
        rows = np.asarray(voxels.point_row[b])
        for r in range(voxels.capacity):
            members = values[b][(rows == r) & mask[b]]
            if len(members):
                np.testing.assert_allclose(vmax[b, r], members.max(0), rtol=1e-6)
                np.testing.assert_allclose(vmean[b, r], members.mean(0), rtol=1e-5)
            else:
                np.testing.assert_array_equal(vmax[b, r], 0.0)
                np.testing.assert_array_equal(vmean[b, r], 0.0)


def test_bfloat16_scatters_keep_their_dtype_and_count_beyond_256():
    """A row of 1,000 bfloat16 elements: the mean within bfloat16 rounding of the float64 mean (a bfloat16
    count stops at 256 and a bfloat16 sum drifts), the maximum exact."""
    rng = np.random.default_rng(1)
    values = jnp.asarray(rng.uniform(1.0, 3.0, (1, 1000, 2)), jnp.bfloat16)
    rows = jnp.asarray(np.repeat([[0, 1]], 500, axis=0).T.reshape(1, 1000), jnp.int32)
    mean, vmax = sparse.scatter_mean(values, rows, 3), sparse.scatter_max(values, rows, 3)
    assert mean.dtype == vmax.dtype == jnp.bfloat16
    exact = np.asarray(values, np.float64)
    for r, members in enumerate((exact[0, :500], exact[0, 500:])):
        np.testing.assert_allclose(np.asarray(mean[0, r], np.float64), members.mean(0), rtol=2**-8)
        np.testing.assert_array_equal(np.asarray(vmax[0, r], np.float64), members.max(0))
    np.testing.assert_array_equal(np.asarray(mean[0, 2], np.float64), 0.0)


def _autodiff_scatter_max(values, rows, num_rows):
    """JAX's own segment_max gradient (ties share it equally), empty rows 0: the reference."""
    out = jax.vmap(lambda v, r: jax.ops.segment_max(v, r, num_segments=num_rows))(values, rows)
    return jnp.where(jnp.isneginf(out), 0.0, out)


def test_scatter_max_gradient_goes_to_the_winner(cloud):
    coords, mask, values, voxels = cloud
    rows = jnp.where(jnp.asarray(mask), voxels.point_row, -3)  # negative rows are dropped too
    weights = jnp.asarray(np.random.default_rng(1).normal(size=(2, voxels.capacity, 3)), jnp.float32)
    loss = lambda f: lambda v: (f(v, rows, voxels.capacity) * weights).sum()  # noqa: E731
    ours = jax.grad(loss(sparse.scatter_max))(jnp.asarray(values))
    np.testing.assert_array_equal(ours, jax.grad(loss(_autodiff_scatter_max))(jnp.asarray(values)))  # no ties
    assert (np.asarray(ours)[~mask] == 0).all()
    # Ties between copies of one row (a gather, then the max): the gathered rows' gradients agree with JAX's.
    source = jnp.asarray(values[:, :8])
    copies = lambda f: lambda s: loss(f)(sparse.gather_rows(s, jnp.asarray(coords[..., 0] % 8)))  # noqa: E731
    ours, ref = jax.grad(copies(sparse.scatter_max))(source), jax.grad(copies(_autodiff_scatter_max))(source)
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-7)
    # Ties between distinct elements: all of the row's gradient goes to the lowest index.
    tied = jax.grad(lambda v: sparse.scatter_max(v, jnp.asarray([[0, 0, 0, 1]]), 2).sum())(
        jnp.asarray([[[1.0], [2.0], [2.0], [5.0]]])
    )
    np.testing.assert_array_equal(tied[0, :, 0], [0.0, 1.0, 0.0, 1.0])
    with jax.enable_x64(True):
        v64 = jnp.asarray(values, jnp.float64)
        g = np.asarray(jax.grad(loss(sparse.scatter_max))(v64))
        direction = np.random.default_rng(2).normal(size=values.shape)
        eps = 1e-6
        f = loss(sparse.scatter_max)
        fd = (float(f(v64 + eps * direction)) - float(f(v64 - eps * direction))) / (2 * eps)
    assert float((g * direction).sum()) == pytest.approx(fd, rel=1e-6)


def test_gather_rows_fills_out_of_range_with_zeros():
    values = jnp.arange(12.0).reshape(1, 4, 3)
    out = sparse.gather_rows(values, jnp.array([[2, 4, 0]]))
    np.testing.assert_array_equal(out[0], [[6, 7, 8], [0, 0, 0], [0, 1, 2]])


def _voxel_features(cloud):
    """Random features on the active voxel rows (zeros on unused rows) and their dense (2, *GRID, 3) grid."""
    _, _, _, voxels = cloud
    rng = np.random.default_rng(1)
    features = rng.normal(size=(2, voxels.capacity, 3)).astype(np.float32) * np.asarray(voxels.mask)[..., None]
    dense = np.zeros((2, *GRID, 3), np.float32)
    for b in range(2):
        c = np.asarray(voxels.coords[b])[np.asarray(voxels.mask[b])]
        dense[b][tuple(c.T)] = features[b][np.asarray(voxels.mask[b])]
    return features, dense


def test_submanifold_conv_equals_dense_conv_at_active_sites(cloud):
    _, _, _, voxels = cloud
    features, dense = _voxel_features(cloud)
    conv = sparse.SubMConv3d(3, 5, rngs=nnx.Rngs(0))
    out = np.asarray(conv(jnp.asarray(features), sparse.neighbour_rows(voxels)))
    reference = jax.lax.conv_general_dilated(
        jnp.asarray(dense), conv.kernel[...], window_strides=(1, 1, 1), padding=((1, 1),) * 3,
        dimension_numbers=("NXYZC", "XYZIO", "NXYZC"), precision="highest",
    )
    for b in range(2):
        rows = np.asarray(voxels.mask[b])
        c = np.asarray(voxels.coords[b])[rows]
        np.testing.assert_allclose(out[b][rows], np.asarray(reference[b])[tuple(c.T)], rtol=1e-5, atol=1e-5)


def test_group_mean_and_bev_max_match_numpy(cloud):
    _, _, _, voxels = cloud
    features, dense = _voxel_features(cloud)
    means = np.asarray(sparse.group_mean(jnp.asarray(features), voxels, 2))
    bev = np.asarray(sparse.bev_max(jnp.asarray(features), voxels))
    for b in range(2):
        rows = np.asarray(voxels.mask[b])
        c = np.asarray(voxels.coords[b])
        for r in np.flatnonzero(rows):
            same_block = rows & np.all(c // 2 == c[r] // 2, axis=1)
            np.testing.assert_allclose(means[b, r], features[b][same_block].mean(0), rtol=1e-5, atol=1e-6)
        occupied = np.zeros(GRID, bool)
        occupied[tuple(c[rows].T)] = True
        column_max = np.where(occupied[..., None], dense[b], -np.inf).max(axis=2)
        np.testing.assert_allclose(bev[b], np.where(np.isinf(column_max), 0.0, column_max), rtol=1e-6)


def test_masked_batch_norm_matches_numpy_and_pytorch_running_stats():
    rng = np.random.default_rng(2)
    x = rng.normal(2.0, 3.0, size=(2, 7, 4)).astype(np.float32)
    mask = rng.random((2, 7)) < 0.6
    bn = sparse.BatchNorm(4)
    bn.scale[...] = jnp.asarray(rng.normal(size=4), jnp.float32)
    bn.bias[...] = jnp.asarray(rng.normal(size=4), jnp.float32)
    y = np.asarray(bn(jnp.asarray(x), jnp.asarray(mask)))
    active = x[mask]
    mean, var = active.mean(0), active.var(0)
    expected = (x - mean) / np.sqrt(var + 1e-5) * np.asarray(bn.scale[...]) + np.asarray(bn.bias[...])
    np.testing.assert_allclose(y[mask], expected[mask], rtol=1e-4, atol=1e-5)
    assert (y[~mask] == 0).all()
    # PyTorch: running = 0.9 running + 0.1 batch, with the unbiased variance.
    np.testing.assert_allclose(bn.mean[...], 0.1 * mean, rtol=1e-5)
    np.testing.assert_allclose(bn.var[...], 0.9 + 0.1 * active.var(0, ddof=1), rtol=1e-5)
    bn.eval()
    y_eval = np.asarray(bn(jnp.asarray(x)))
    running = (x - np.asarray(bn.mean[...])) / np.sqrt(np.asarray(bn.var[...]) + 1e-5)
    np.testing.assert_allclose(y_eval, running * np.asarray(bn.scale[...]) + np.asarray(bn.bias[...]), rtol=1e-4, atol=1e-5)
