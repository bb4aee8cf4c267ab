"""Sparse voxel operations without a sparse-convolution library: fixed-capacity voxel lists, scatter, SubM conv.

A voxel list holds, per sample, the active voxels of one grid in ``capacity`` rows (sorted by linear key, unused
rows masked) and, for every point, the row of the voxel it falls in (``capacity`` = no voxel). Shapes are static,
so everything jit-compiles once; rows are per sample, so batch statistics (``BatchNorm`` with a mask) span the
whole batch, as spconv's BatchNorm1d over the concatenated batch does. Grids are (X, Y, Z), keys C order, z fastest.
"""

from __future__ import annotations

import functools
import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

# PyTorch's default initialisers, shared with the Mamba layers (one definition in the package).
from omega_jax.ssc.torch_init import torch_kernel_init

__all__ = [
    "VoxelList",
    "linear_key",
    "voxelize",
    "scatter_max",
    "scatter_mean",
    "gather_rows",
    "group_mean",
    "neighbour_rows",
    "bev_max",
    "SubMConv3d",
    "BatchNorm",
]


@flax.struct.dataclass
class VoxelList:
    """Active voxels of a (X, Y, Z) grid, per sample, in fixed-capacity rows.

    keys int32 (B, cap): linear keys ascending, ``prod(grid)`` on unused rows; coords int32 (B, cap, 3): voxel
    indices (x, y, z); mask bool (B, cap); point_row int32 (B, P): each point's row, ``cap`` where the point is
    masked (or its voxel did not fit). ``grid`` is static.
    """

    keys: jax.Array
    coords: jax.Array
    mask: jax.Array
    point_row: jax.Array
    grid: tuple[int, int, int] = flax.struct.field(pytree_node=False)

    @property
    def capacity(self) -> int:
        return self.keys.shape[1]


def linear_key(coords: jax.Array, grid: tuple[int, int, int]) -> jax.Array:
    """int32 (...,): C-order key ((x * Y) + y) * Z + z of voxel indices coords int (..., 3)."""
    _, ny, nz = grid
    coords = coords.astype(jnp.int32)
    return (coords[..., 0] * ny + coords[..., 1]) * nz + coords[..., 2]


def _decode_key(keys: jax.Array, grid: tuple[int, int, int]) -> jax.Array:
    _, ny, nz = grid
    return jnp.stack([keys // (ny * nz), (keys // nz) % ny, keys % nz], axis=-1)


def _unique_rows(keys: jax.Array, valid: jax.Array, capacity: int, sentinel: int):
    """One sample: sorted unique keys (capacity,) padded with ``sentinel``, and each element's row (or capacity)."""
    keys = jnp.where(valid, keys, sentinel)
    order = jnp.argsort(keys)
    sorted_keys = keys[order]
    first = jnp.concatenate([jnp.ones((1,), bool), sorted_keys[1:] != sorted_keys[:-1]])
    rank_sorted = jnp.cumsum(first) - 1
    unique = jnp.full((capacity,), sentinel, jnp.int32).at[rank_sorted].set(sorted_keys, mode="drop")
    rank = jnp.zeros_like(rank_sorted).at[order].set(rank_sorted)
    row = jnp.where(valid & (rank < capacity), rank, capacity)
    return unique, row.astype(jnp.int32)


def voxelize(coords: jax.Array, point_mask: jax.Array, grid: tuple[int, int, int], capacity: int | None = None) -> VoxelList:
    """The voxel list of points with voxel indices coords int (B, P, 3) and point_mask bool (B, P).

    capacity: rows per sample, default min(P, prod(grid)), which always holds every occupied voxel. Points outside
    the grid are treated as masked.
    """
    grid = tuple(int(g) for g in grid)
    cells = math.prod(grid)
    capacity = min(coords.shape[1], cells) if capacity is None else capacity
    inside = point_mask & jnp.all((coords >= 0) & (coords < jnp.asarray(grid)), axis=-1)
    keys = linear_key(coords, grid)
    unique, rows = jax.vmap(lambda k, v: _unique_rows(k, v, capacity, cells))(keys, inside)
    mask = unique < cells
    voxel_coords = jnp.where(mask[..., None], _decode_key(unique, grid), 0)
    return VoxelList(keys=unique, coords=voxel_coords, mask=mask, point_row=rows, grid=grid)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _segment_max(values: jax.Array, rows: jax.Array, num_rows: int) -> jax.Array:
    """(num_rows, C) maximum of values (N, C) per row int (N,); empty rows 0, rows outside dropped."""
    out = jax.ops.segment_max(values, rows, num_segments=num_rows)
    return jnp.where(jnp.isneginf(out), jnp.zeros((), out.dtype), out)


def _segment_max_fwd(values, rows, num_rows):
    # The backward pass needs only which element won each (row, channel): one bool per element, where JAX's own
    # rule keeps three (N, C) float arrays to share the gradient among ties. Ties go to the lowest index, a
    # valid subgradient, and where tied elements are copies of one row (a gather, then this max), the same one.
    # Empty rows have no winner, so their zeros pass no gradient, as a constant's would.
    out = _segment_max(values, rows, num_rows)
    n = values.shape[0]
    index = jnp.arange(n, dtype=jnp.int32)[:, None]
    rows = jnp.where((rows >= 0) & (rows < num_rows), rows, num_rows)  # one out-of-range value, filled below
    at = jnp.take(out, rows, axis=0, mode="fill", fill_value=jnp.nan)
    first = jax.ops.segment_min(jnp.where(values == at, index, n), rows, num_segments=num_rows)
    won = jnp.take(first, rows, axis=0, mode="fill", fill_value=n) == index
    return out, (won, rows)


def _segment_max_bwd(num_rows, residuals, g):
    won, rows = residuals
    return jnp.where(won, jnp.take(g, rows, axis=0, mode="fill", fill_value=0), 0).astype(g.dtype), None


_segment_max.defvjp(_segment_max_fwd, _segment_max_bwd)


def scatter_max(values: jax.Array, rows: jax.Array, num_rows: int) -> jax.Array:
    """(B, num_rows, C): per row the maximum of values (B, N, C) with rows int (B, N); empty rows 0.

    Elements whose row is outside [0, num_rows) are dropped. The gradient goes to each (row, channel)'s winner,
    the lowest-indexed element among ties. Compared in float32 (exact: the maximum is one of the values), as
    a GPU's bfloat16 scatter is a slow compare-and-swap loop; the result has values' dtype.
    """
    wide = values.astype(jnp.promote_types(values.dtype, jnp.float32))
    return jax.vmap(lambda v, r: _segment_max(v, r, num_rows))(wide, rows).astype(values.dtype)


def scatter_mean(values: jax.Array, rows: jax.Array, num_rows: int) -> jax.Array:
    """(B, num_rows, C): per row the mean of values (B, N, C) with rows int (B, N); empty rows 0.

    Sums and counts in float32 whatever values' dtype: a bfloat16 count is exact only up to 256, and a GPU's
    bfloat16 scatter-add is slow. The mean has values' dtype."""
    wide = jnp.promote_types(values.dtype, jnp.float32)

    def one(v, r):
        total = jax.ops.segment_sum(v.astype(wide), r, num_segments=num_rows)
        count = jax.ops.segment_sum(jnp.ones(r.shape, wide), r, num_segments=num_rows)
        return (total / jnp.maximum(count, 1)[:, None]).astype(v.dtype)

    return jax.vmap(one)(values, rows)


def gather_rows(values: jax.Array, rows: jax.Array) -> jax.Array:
    """(B, N, C): values (B, R, C) at rows int (B, N); a row outside [0, R) gives zeros."""
    return jax.vmap(lambda v, r: jnp.take(v, r, axis=0, mode="fill", fill_value=0))(values, rows)


def group_mean(features: jax.Array, voxels: VoxelList, factor: int) -> jax.Array:
    """(B, cap, C): for each voxel the mean of features (B, cap, C) over the active voxels of its factor^3 block.

    Blocks are (x // factor, y // factor, z // factor) on a grid of ceil(n / factor) cells (SGFE's pooling).
    """
    pooled_grid = tuple(-(-g // factor) for g in voxels.grid)
    cells = math.prod(pooled_grid)
    groups = jnp.where(voxels.mask, linear_key(voxels.coords // factor, pooled_grid), cells)
    return gather_rows(scatter_mean(features, groups, cells), groups)


def _search_sorted(keys: jax.Array, queries: jax.Array) -> jax.Array:
    """``jnp.searchsorted(keys, queries)``, unrolled off the CPU: the default method is a while loop, which on a
    GPU launches kernels and copies its carry at each of its ~log2(len(keys)) steps; a CPU runs the unrolled
    one slower, so it keeps the default."""
    return jax.lax.platform_dependent(
        keys, queries, cpu=jnp.searchsorted, default=lambda k, q: jnp.searchsorted(k, q, method="scan_unrolled")
    )


def neighbour_rows(voxels: VoxelList, kernel: int = 3) -> jax.Array:
    """int32 (B, cap, kernel^3): the row of each voxel's neighbour at every kernel offset, cap where inactive.

    Offsets run over (dx, dy, dz) in C order (dz fastest), each in -(kernel // 2) .. kernel // 2; a masked voxel
    has no neighbours. Found by binary search in the sorted keys (no dense lookup grid).
    """
    half = kernel // 2
    steps = np.arange(-half, half + 1)
    offsets = jnp.asarray(np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), axis=-1).reshape(-1, 3))
    capacity = voxels.capacity

    def one(keys, coords, mask):
        nb = coords[:, None, :] + offsets[None, :, :]  # (cap, K, 3)
        inside = mask[:, None] & jnp.all((nb >= 0) & (nb < jnp.asarray(voxels.grid)), axis=-1)
        nb_keys = linear_key(nb, voxels.grid)
        pos = jnp.clip(_search_sorted(keys, nb_keys), 0, capacity - 1)
        found = inside & (keys[pos] == nb_keys)
        return jnp.where(found, pos, capacity).astype(jnp.int32)

    return jax.vmap(one)(voxels.keys, voxels.coords, voxels.mask)


def bev_max(features: jax.Array, voxels: VoxelList) -> jax.Array:
    """(B, X, Y, C): max over z of the active voxels' features (B, cap, C) per (x, y) column; empty columns 0."""
    nx, ny, _ = voxels.grid
    cells = jnp.where(voxels.mask, voxels.coords[..., 0] * ny + voxels.coords[..., 1], nx * ny)
    out = scatter_max(features, cells, nx * ny)
    return out.reshape(out.shape[0], nx, ny, out.shape[-1])


class SubMConv3d(nnx.Module):
    """Submanifold 3D convolution (spconv SubMConv3d, no bias): outputs at the input's active voxels only.

    ``__call__(features, neighbours)``: features (B, cap, in) and ``neighbour_rows`` (B, cap, k^3) ->
    (B, cap, out), each output the sum over active neighbours of kernel[dx, dy, dz] @ feature (cross-correlation,
    like ``lax.conv_general_dilated``). kernel: (k, k, k, in, out) over (x, y, z) offsets.
    """

    def __init__(self, in_features: int, out_features: int, kernel_size: int = 3, *, dtype=jnp.float32, rngs: nnx.Rngs):
        shape = (kernel_size,) * 3 + (in_features, out_features)
        self.kernel = nnx.Param(torch_kernel_init()(rngs.params(), shape, jnp.float32))
        self.dtype = dtype

    def __call__(self, features: jax.Array, neighbours: jax.Array) -> jax.Array:
        *_, cin, cout = self.kernel.shape
        gathered = gather_rows(features.astype(self.dtype), neighbours.reshape(neighbours.shape[0], -1))
        gathered = gathered.reshape(*neighbours.shape[:2], -1)  # (B, cap, k^3 * in), offset-major
        return gathered @ self.kernel[...].reshape(-1, cout).astype(self.dtype)


class BatchNorm(nnx.Module):
    """Batch normalisation with PyTorch's semantics and an optional mask (BatchNorm1d over active voxels, BN2d).

    ``__call__(x, mask=None)``: x (..., C); statistics over every axis but the last, restricted to ``mask`` (x's
    shape without C) when given; masked-out entries come back as 0. Training normalises with the biased batch
    variance and updates running_mean/var with momentum 0.1 (the variance unbiased); ``use_running_average=True``
    (``model.eval()``) uses the running statistics. Statistics in float32, output in x's dtype.
    """

    def __init__(self, num_features: int, *, momentum: float = 0.1, epsilon: float = 1e-5, use_running_average: bool = False):
        self.scale = nnx.Param(jnp.ones((num_features,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((num_features,), jnp.float32))
        self.mean = nnx.BatchStat(jnp.zeros((num_features,), jnp.float32))
        self.var = nnx.BatchStat(jnp.ones((num_features,), jnp.float32))
        self.momentum = momentum
        self.epsilon = epsilon
        self.use_running_average = use_running_average

    def __call__(self, x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        x32 = x.astype(jnp.float32)
        if self.use_running_average:
            mean, var = self.mean[...], self.var[...]
        else:
            weight = jnp.ones(x.shape[:-1], jnp.float32) if mask is None else mask.astype(jnp.float32)
            axes = tuple(range(x.ndim - 1))
            count = weight.sum()
            mean = (x32 * weight[..., None]).sum(axes) / jnp.maximum(count, 1.0)
            var = (jnp.square(x32 - mean) * weight[..., None]).sum(axes) / jnp.maximum(count, 1.0)
            unbiased = var * count / jnp.maximum(count - 1.0, 1.0)
            self.mean[...] = jax.lax.stop_gradient((1 - self.momentum) * self.mean[...] + self.momentum * mean)
            self.var[...] = jax.lax.stop_gradient((1 - self.momentum) * self.var[...] + self.momentum * unbiased)
        y = (x32 - mean) * jax.lax.rsqrt(var + self.epsilon) * self.scale[...] + self.bias[...]
        if mask is not None:
            y = jnp.where(mask[..., None], y, 0.0)
        return y.astype(x.dtype)

    def set_view(self, use_running_average: bool | None = None):
        """``nnx.view`` hook: switch between batch and running statistics."""
        if use_running_average is not None:
            self.use_running_average = use_running_average
