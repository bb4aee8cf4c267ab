"""OccMamba, OMEGA's semantic scene-completion network, in Flax NNX.

OccMamba is SSC-RS (a sparse semantic branch, a dense geometry branch and a BEV U-Net fusing both) with six Mamba
layers: Sem-Mamba on the semantic branch's three BEV maps, Geo-Mamba after each geometry stage. The module
follows the public PyTorch code (jmwang0117/Occ-Mamba on Jieqianyu/SSC-RS), quirks included; where the paper's text
and the code disagree, the code wins and the docstring says so.

Layouts are channels-last with the grid axes in the dataset's order: 3D tensors (B, X, Y, Z, C), BEV maps
(B, X, Y, C). The Mamba layers flatten x fastest, then y, then z, which is the reference's (z, y, x) C order.
Kernels are laid out over (x, y, z) offsets; a converted PyTorch checkpoint needs its (z, y, x) kernels flipped.

Inputs are a batch of the data pipeline (``omega_jax.ssc.data.load_sample`` stacked): points float32 (B, P, 4) metres
and remission with point_mask bool (B, P), occupancy uint8 (B, X, Y, Z) from ``voxels/*.bin``, and for the
auxiliary losses point_labels uint8 (B, P) in 0..19 (255 padding).

Modes: ``model.train()`` (batch statistics, dropout; pass ``dropout_key``) and ``model.eval()`` (running
statistics, no dropout), or ``nnx.view``. A pure step works on split state: ``graphdef, state = nnx.split(model)``,
``nnx.merge(graphdef, state)`` inside ``jax.jit``, ``nnx.state(model)`` back out (batch statistics change in train
mode; under ``jax.grad`` merge with ``copy=True`` so that they can be written). ``registry.init_model`` builds a model
with one compiled initialisation, ``make_predict`` the jitted inference function.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from omega_jax.ssc.losses import semantic_target
from omega_jax.ssc.sparse import (
    BatchNorm,
    SubMConv3d,
    VoxelList,
    bev_max,
    gather_rows,
    group_mean,
    neighbour_rows,
    scatter_max,
    scatter_mean,
    voxelize,
)

# PyTorch's default initialisers live in torch_init.py, shared with the Mamba layers and the sparse convolutions.
from omega_jax.ssc.ssm import MambaLayer
from omega_jax.ssc.torch_init import torch_bias_init, torch_kernel_init

__all__ = [
    "OccMambaConfig",
    "PRESETS",
    "paper",
    "tiny",
    "OccMamba",
    "OccMambaOutput",
    "PointVoxels",
    "point_voxels",
    "point_offsets",
    "upsample_bilinear_align_corners",
    "class_major_logits",
    "voxel_majority_label",
    "param_count",
    "param_counts",
    "make_predict",
]

# Point-quantisation scales of the reference (scale 6 is computed there but never used, so it is left out).
VFE_SCALES = (0.5, 1)
SEMANTIC_SCALES = (1, 2, 4, 8)
SGFE_POOLING = (2, 4, 6, 8)  # relative to the stage's own grid
SPARSE_SLOPE = 0.1  # LeakyReLU in the sparse blocks and the semantic heads
BEV_SLOPE = 0.01  # LeakyReLU in the BEV U-Net (PyTorch's default)


@dataclasses.dataclass(frozen=True)
class OccMambaConfig:
    """Grid, widths and switches of the network; the defaults are the reference (``paper``).

    grid_shape: (X, Y, Z) voxels of voxel_size metres from origin (the LiDAR frame); X and Y divisible by 16, Z by
    8. point_features: the VFE width (the reference ties it to Z = 32). semantic_channels: outputs of the three
    semantic stages (their inputs are point_features and the previous outputs; SGFE reduces to the input width).
    geometry_channels: the three geometry stages. geometry_bev_channels: (b1, h): the stage-1 BEV reduction is
    in -> h -> b1 and the stage-2 one in -> h (the reference's 256 -> 128 -> 64 and 256 -> 128); stage 3 is the
    z-flattened features. geometry_aux_hidden: hidden widths of the 2-class heads. bev_channels: inc and the four
    down stages of the U-Net; bev_up_channels: its four up stages. sem_mamba / geo_mamba: the paper's ablations.
    aux_heads: build the train-only heads (19-class semantic, 2-class completion). vfe_centre_quirk: the
    reference measures the scale-0.5 voxel centre with the 0.2 m spacing (False: the true 0.1 m).
    compute_dtype: "float32" or "bfloat16" for the convolutions and linears; scans, statistics and logits stay
    float32. remat: recompute the activations of the semantic stages (SFE, SGFE, their heads), the geometry
    ResBlocks, the Mamba layers and the U-Net's double convs in the backward pass instead of saving them: less
    training memory, more compute.
    """

    grid_shape: tuple[int, int, int] = (256, 256, 32)
    origin: tuple[float, float, float] = (0.0, -25.6, -2.0)
    voxel_size: float = 0.2
    num_classes: int = 20
    point_features: int = 32
    semantic_channels: tuple[int, int, int] = (64, 128, 256)
    semantic_aux_hidden: int = 64
    geometry_channels: tuple[int, int, int] = (16, 32, 64)
    geometry_bev_channels: tuple[int, int] = (64, 128)
    geometry_aux_hidden: tuple[int, int, int] = (16, 32, 32)
    bev_channels: tuple[int, int, int, int, int] = (64, 128, 256, 512, 512)
    bev_up_channels: tuple[int, int, int, int] = (512, 256, 128, 128)
    dropout: float = 0.5
    sem_mamba: bool = True
    geo_mamba: bool = True
    scan_order: str = "raster"
    scan_impl: str = "auto"
    chunk_size: int = 1024
    aux_heads: bool = True
    vfe_centre_quirk: bool = True
    compute_dtype: str = "float32"
    remat: bool = False

    def __post_init__(self):
        nx, ny, nz = self.grid_shape
        if nx % 16 or ny % 16 or nz % 8:
            raise ValueError(f"grid_shape must have X, Y divisible by 16 and Z by 8, got {self.grid_shape}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")

    def scale_grid(self, scale: float) -> tuple[int, int, int]:
        """Voxels per axis at a quantisation scale: floor(n / scale), as the reference computes them."""
        return tuple(int(n // scale) for n in self.grid_shape)


def paper(**overrides) -> OccMambaConfig:
    """The reference network: about 23.76 M parameters at inference, 23.79 M with the aux heads."""
    return OccMambaConfig(**overrides)


def tiny(**overrides) -> OccMambaConfig:
    """The same architecture at small widths (a few hundred thousand parameters) for CPU tests and demos."""
    widths = dict(
        point_features=8, semantic_channels=(16, 32, 64), semantic_aux_hidden=16, geometry_channels=(4, 8, 16),
        geometry_bev_channels=(16, 32), geometry_aux_hidden=(4, 8, 8), bev_channels=(16, 32, 48, 64, 64),
        bev_up_channels=(64, 48, 32, 32),
    )
    return OccMambaConfig(**(widths | overrides))


PRESETS: dict[str, Callable[..., OccMambaConfig]] = {"paper": paper, "tiny": tiny}


# ----------------------------------------------------------------------------------------------
# Building blocks
# ----------------------------------------------------------------------------------------------


def _linear(cin: int, cout: int, *, bias: bool = True, dtype=jnp.float32, rngs: nnx.Rngs) -> nnx.Linear:
    """A Linear (or 1x1 conv) with PyTorch's default initialisation."""
    return nnx.Linear(
        cin, cout, use_bias=bias, kernel_init=torch_kernel_init(), bias_init=torch_bias_init(cin),
        dtype=dtype, param_dtype=jnp.float32, rngs=rngs,
    )


def _conv(cin: int, cout: int, kernel: int, ndim: int, *, stride: int = 1, dilation: int = 1, dtype, rngs) -> nnx.Conv:
    """A k^ndim convolution with bias, symmetric PyTorch padding dilation * (k // 2) and PyTorch's default init."""
    pad = dilation * (kernel // 2)
    return nnx.Conv(
        cin, cout, kernel_size=(kernel,) * ndim, strides=stride, padding=((pad, pad),) * ndim,
        kernel_dilation=dilation, kernel_init=torch_kernel_init(), bias_init=torch_bias_init(cin * kernel**ndim),
        dtype=dtype, param_dtype=jnp.float32, rngs=rngs,
    )


def _max_pool(x: jax.Array) -> jax.Array:
    """2x max pooling over every spatial axis of x (B, *spatial, C); spatial sizes must be even."""
    b, *spatial, c = x.shape
    split = [d for n in spatial for d in (n // 2, 2)]
    return x.reshape(b, *split, c).max(axis=tuple(range(2, 2 * len(spatial) + 1, 2)))


def _apply(module: nnx.Module, *args):
    return module(*args)


def _run(module: nnx.Module, remat: bool, *args):
    """``module(*args)``; with ``remat`` its activations are recomputed in the backward pass, not saved."""
    return nnx.remat(_apply)(module, *args) if remat else module(*args)


def _leaky(x: jax.Array, slope: float) -> jax.Array:
    return jax.nn.leaky_relu(x, slope)


def _mamba_layer(channels: int, config: OccMambaConfig, rngs: nnx.Rngs) -> MambaLayer:
    """Sem-/Geo-Mamba; always float32 (the scan state and instance norm want it)."""
    return MambaLayer(
        channels, scan_order=config.scan_order, chunk_size=config.chunk_size, scan_impl=config.scan_impl,
        dtype=jnp.float32, rngs=rngs,
    )


def upsample_bilinear_align_corners(x: jax.Array, factor: int = 2) -> jax.Array:
    """(B, H * factor, W * factor, C): bilinear up-sampling of x (B, H, W, C) with align_corners=True.

    PyTorch's ``nn.Upsample(mode="bilinear", align_corners=True)``: output pixel i samples the input at
    i * (n_in - 1) / (n_out - 1), so the corner pixels coincide (``jax.image.resize`` uses half-pixel centres).
    Done as two small interpolation matrices, exact and cheap.
    """

    def weights(n_in: int) -> np.ndarray:
        n_out = n_in * factor
        src = np.arange(n_out) * ((n_in - 1) / (n_out - 1) if n_out > 1 else 0.0)
        lo = np.minimum(np.floor(src).astype(int), n_in - 1)
        hi = np.minimum(lo + 1, n_in - 1)
        frac = src - lo
        w = np.zeros((n_out, n_in), np.float32)
        np.add.at(w, (np.arange(n_out), lo), 1.0 - frac)
        np.add.at(w, (np.arange(n_out), hi), frac)
        return w

    wh = jnp.asarray(weights(x.shape[1]), x.dtype)
    ww = jnp.asarray(weights(x.shape[2]), x.dtype)
    return jnp.einsum("oh,bhwc,pw->bopc", wh, x, ww)


def class_major_logits(head: jax.Array, num_classes: int) -> jax.Array:
    """(B, X, Y, Z, classes) logits from the head's BEV output (B, X, Y, classes * Z), channel = class * Z + z."""
    b, nx, ny, channels = head.shape
    return head.reshape(b, nx, ny, num_classes, channels // num_classes).transpose(0, 1, 2, 4, 3)


# ----------------------------------------------------------------------------------------------
# Points -> voxels (non-parametric bookkeeping)
# ----------------------------------------------------------------------------------------------


@flax.struct.dataclass
class PointVoxels:
    """Per quantisation scale: each point's voxel index int32 (B, P, 3) and the voxel list of the occupied voxels."""

    indices: dict[float, jax.Array]
    voxels: dict[float, VoxelList]


def point_voxels(points: jax.Array, point_mask: jax.Array, config: OccMambaConfig) -> PointVoxels:
    """Quantises points (B, P, >=3) at scales 0.5, 1, 2, 4, 8 the way SSC-RS does.

    Index = floor((xyz - min) / (max - min) * floor(n / scale)) per axis; points off ``point_mask`` or outside the
    box are left out of every voxel list.
    """
    lo = jnp.asarray(config.origin, jnp.float32)
    extent = config.voxel_size * jnp.asarray(config.grid_shape, jnp.float32)
    xyz = points[..., :3].astype(jnp.float32)
    valid = point_mask & jnp.all((xyz > lo) & (xyz < lo + extent), axis=-1)
    indices, voxels = {}, {}
    for scale in sorted(set(VFE_SCALES) | set(SEMANTIC_SCALES)):
        grid = config.scale_grid(scale)
        idx = jnp.floor((xyz - lo) / extent * jnp.asarray(grid, jnp.float32)).astype(jnp.int32)
        indices[scale] = jnp.clip(idx, 0, jnp.asarray(grid) - 1)
        voxels[scale] = voxelize(indices[scale], valid, grid)
    return PointVoxels(indices=indices, voxels=voxels)


def voxel_majority_label(point_labels: jax.Array, voxels: VoxelList, num_labels: int = 20) -> jax.Array:
    """int32 (B, cap): the most frequent point label (0..num_labels-1) in each voxel, 255 on empty rows.

    Unlabelled points (0) vote too, as in SSC-RS's ``voxel_sem_target``; ties go to the smaller label.
    """
    labels = point_labels.astype(jnp.int32)
    cap = voxels.capacity
    ok = (voxels.point_row < cap) & (labels < num_labels)
    cell = jnp.where(ok, voxels.point_row * num_labels + labels, cap * num_labels)
    counts = jax.vmap(lambda c: jax.ops.segment_sum(jnp.ones_like(c), c, num_segments=cap * num_labels))(cell)
    counts = counts.reshape(-1, cap, num_labels)
    return jnp.where(counts.sum(-1) > 0, jnp.argmax(counts, axis=-1), 255).astype(jnp.int32)


# ----------------------------------------------------------------------------------------------
# Point preprocessor (SSC-RS PcPreprocessor)
# ----------------------------------------------------------------------------------------------


def point_offsets(
    xyz: jax.Array, indices: jax.Array, voxels: VoxelList, spacing: float, origin: tuple[float, float, float]
) -> jax.Array:
    """(B, P, 6): each point's xyz (B, P, 3) metres minus the mean of its voxel's points, and minus the centre
    (indices + 0.5) * spacing + origin of its voxel (indices int (B, P, 3))."""
    mean = gather_rows(scatter_mean(xyz, voxels.point_row, voxels.capacity), voxels.point_row)
    centre = (indices.astype(jnp.float32) + 0.5) * spacing + jnp.asarray(origin, jnp.float32)
    return jnp.concatenate([xyz - mean, xyz - centre], axis=-1)


class VFELayer(nnx.Module):
    """Per-point features of one scale: Linear(10) * Linear(6) (no activation), then cat with the voxel's max.

    ``__call__(features, offsets, voxels)``: features (B, P, 10), offsets (B, P, 6) -> (B, P, 2 * units).
    """

    def __init__(self, units: int, *, rngs: nnx.Rngs):
        self.linear = _linear(10, units, rngs=rngs)
        self.weight_linear = _linear(6, units, rngs=rngs)

    def __call__(self, features: jax.Array, offsets: jax.Array, voxels: VoxelList) -> jax.Array:
        a = self.linear(features) * self.weight_linear(offsets)
        voxel_max = gather_rows(scatter_max(a, voxels.point_row, voxels.capacity), voxels.point_row)
        return jnp.concatenate([a, voxel_max], axis=-1)


class PointPreprocessor(nnx.Module):
    """Multi-scale VFE: scale-0.5 and scale-1 point features fused into ``point_features``-D scale-1 voxel features.

    Per scale the 10-D point feature is (x, y, z, r, xyz - mean of the voxel's points, xyz - voxel centre); the
    last six dims also gate the VFE. Aggregation: ReLU(Linear(offsets at scale 1)) * ReLU(Linear(cat of both
    scales)) -> Linear -> max over each scale-1 voxel. Float32 throughout (metres need the precision).
    ``__call__(points, pv)``: points (B, P, 4), ``PointVoxels`` -> (B, cap1, point_features).
    """

    def __init__(self, config: OccMambaConfig, *, rngs: nnx.Rngs):
        width = config.point_features
        self.vfe = nnx.List([VFELayer(width // 2, rngs=rngs) for _ in VFE_SCALES])
        self.mean_proj = _linear(6, width, rngs=rngs)
        self.feature_proj = _linear(width * len(VFE_SCALES), width, rngs=rngs)
        self.fusion = _linear(width, width, rngs=rngs)
        self.origin = config.origin
        self.voxel_size = config.voxel_size
        self.centre_quirk = config.vfe_centre_quirk

    def __call__(self, points: jax.Array, pv: PointVoxels) -> jax.Array:
        points = points.astype(jnp.float32)
        per_scale, offsets = [], {}
        for scale, vfe in zip(VFE_SCALES, self.vfe):
            # The reference spaces centres by 0.2 m at every scale, so its scale-0.5 centres are wrong (quirk).
            spacing = self.voxel_size if self.centre_quirk else self.voxel_size * scale
            offsets[scale] = point_offsets(
                points[..., :3], pv.indices[scale], pv.voxels[scale], spacing, self.origin
            )
            features = jnp.concatenate([points[..., :4], offsets[scale]], axis=-1)
            per_scale.append(vfe(features, offsets[scale], pv.voxels[scale]))
        g = jax.nn.relu(self.mean_proj(offsets[1])) * jax.nn.relu(self.feature_proj(jnp.concatenate(per_scale, -1)))
        voxels = pv.voxels[1]
        return scatter_max(self.fusion(g), voxels.point_row, voxels.capacity)


# ----------------------------------------------------------------------------------------------
# Semantic branch (sparse)
# ----------------------------------------------------------------------------------------------


class SparseBasicBlock(nnx.Module):
    """SFE: LeakyReLU(BN(1x1 conv) + BN(SubM3 -> BN -> LeakyReLU -> SubM3)), convs without bias, slope 0.1.

    ``__call__(x, neighbours, mask)``: x (B, cap, C) -> (B, cap, C); statistics over the active voxels only.
    """

    def __init__(self, channels: int, *, dtype, rngs: nnx.Rngs):
        self.shortcut = _linear(channels, channels, bias=False, dtype=dtype, rngs=rngs)
        self.shortcut_norm = BatchNorm(channels)
        self.conv1 = SubMConv3d(channels, channels, dtype=dtype, rngs=rngs)
        self.norm1 = BatchNorm(channels)
        self.conv2 = SubMConv3d(channels, channels, dtype=dtype, rngs=rngs)
        self.norm2 = BatchNorm(channels)

    def __call__(self, x: jax.Array, neighbours: jax.Array, mask: jax.Array) -> jax.Array:
        identity = self.shortcut_norm(self.shortcut(x), mask)
        out = _leaky(self.norm1(self.conv1(x, neighbours), mask), SPARSE_SLOPE)
        out = self.norm2(self.conv2(out, neighbours), mask)
        return _leaky(identity + out, SPARSE_SLOPE)


class SGFE(nnx.Module):
    """Semantic-guided feature extraction: multi-scale pooled attention, then a projection to ``cout``.

    R = ReLU(Linear(x)); per pooling factor p a block mean of R broadcast back, A_p = ReLU(Linear(mean));
    gates sigmoid(Linear_p(ReLU(Linear(sum_p A_p)))); U = Linear(sum_p A_p * gate_p);
    out = Linear(ReLU(Linear(cat(R, U)))). ``__call__(x, voxels)``: (B, cap, cin) -> (B, cap, cout).
    """

    def __init__(self, cin: int, cout: int, reduce: int, *, dtype, rngs: nnx.Rngs):
        half = reduce // 2
        self.reduce = _linear(cin, reduce, dtype=dtype, rngs=rngs)
        self.pool_fcs = nnx.List([_linear(reduce, half, dtype=dtype, rngs=rngs) for _ in SGFE_POOLING])
        self.gate_fcs = nnx.List([_linear(half, half, dtype=dtype, rngs=rngs) for _ in SGFE_POOLING])
        # Built but never called by the reference (its forward skips it); kept so that the parameter count and a
        # converted checkpoint match.
        self.scale_selection = _linear(len(SGFE_POOLING) * half, reduce, dtype=dtype, rngs=rngs)
        self.squeeze = _linear(half, half, bias=False, dtype=dtype, rngs=rngs)
        self.expand = _linear(half, reduce, bias=False, dtype=dtype, rngs=rngs)
        self.out_hidden = _linear(2 * reduce, reduce, bias=False, dtype=dtype, rngs=rngs)
        self.out = _linear(reduce, cout, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array, voxels: VoxelList) -> jax.Array:
        reduced = jax.nn.relu(self.reduce(x))
        pooled = [jax.nn.relu(fc(group_mean(reduced, voxels, p))) for p, fc in zip(SGFE_POOLING, self.pool_fcs)]
        squeezed = jax.nn.relu(self.squeeze(sum(pooled)))
        attended = sum(a * jax.nn.sigmoid(gate(squeezed)) for a, gate in zip(pooled, self.gate_fcs))
        joined = jnp.concatenate([reduced, self.expand(attended)], axis=-1)
        return self.out(jax.nn.relu(self.out_hidden(joined)))


class SemanticHead(nnx.Module):
    """Train-only voxel classifier: Linear (no bias) -> BN over active voxels -> LeakyReLU(0.1) -> Linear."""

    def __init__(self, cin: int, hidden: int, num_classes: int, *, dtype, rngs: nnx.Rngs):
        self.hidden = _linear(cin, hidden, bias=False, dtype=dtype, rngs=rngs)
        self.norm = BatchNorm(hidden)
        self.out = _linear(hidden, num_classes, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        return self.out(_leaky(self.norm(self.hidden(x), mask), SPARSE_SLOPE)).astype(jnp.float32)


class SemanticStage(nnx.Module):
    """One semantic stage: SFE on the input voxels, SGFE, down-sampling through the points, BEV map.

    Down-sampling gathers the SGFE output to the points (point -> input voxel) and scatter-maxes it into the
    voxels the points occupy at the next scale. The BEV map is the max over z (empty columns 0), then Sem-Mamba,
    which post-processes the map only: the voxel features passed on (and to the head) are untouched.
    ``__call__(x, vin, vout, aux)`` -> (voxel features (B, cap_out, cout), BEV (B, X', Y', cout) float32,
    head logits (B, cap_out, classes - 1) or None).
    """

    def __init__(self, cin: int, cout: int, config: OccMambaConfig, *, rngs: nnx.Rngs):
        dtype = jnp.dtype(config.compute_dtype)
        self.sfe = SparseBasicBlock(cin, dtype=dtype, rngs=rngs)
        self.sgfe = SGFE(cin, cout, cin, dtype=dtype, rngs=rngs)
        self.mamba = _mamba_layer(cout, config, rngs) if config.sem_mamba else None
        self.remat = config.remat
        self.head = (
            SemanticHead(cout, config.semantic_aux_hidden, config.num_classes - 1, dtype=dtype, rngs=rngs)
            if config.aux_heads else None
        )

    def __call__(self, x: jax.Array, vin: VoxelList, vout: VoxelList, aux: bool):
        x = _run(self.sfe, self.remat, x, neighbour_rows(vin), vin.mask)
        projected = gather_rows(_run(self.sgfe, self.remat, x, vin), vin.point_row)
        out = scatter_max(projected, vout.point_row, vout.capacity)
        bev = bev_max(out, vout).astype(jnp.float32)
        if self.mamba is not None:
            bev = _run(self.mamba, self.remat, bev)
        logits = _run(self.head, self.remat, out, vout.mask) if aux else None
        return out, bev, logits


class SemanticBranch(nnx.Module):
    """Three semantic stages from the scale-1 VFE voxels to scales 2, 4, 8.

    ``__call__(features, pv, aux)`` -> (three BEV maps, three head logits or Nones).
    """

    def __init__(self, config: OccMambaConfig, *, rngs: nnx.Rngs):
        widths = (config.point_features, *config.semantic_channels)
        self.stages = nnx.List([SemanticStage(widths[k], widths[k + 1], config, rngs=rngs) for k in range(3)])

    def __call__(self, features: jax.Array, pv: PointVoxels, aux: bool):
        bevs, logits = [], []
        for k, stage in enumerate(self.stages):
            vin, vout = pv.voxels[SEMANTIC_SCALES[k]], pv.voxels[SEMANTIC_SCALES[k + 1]]
            features, bev, stage_logits = stage(features, vin, vout, aux)
            bevs.append(bev)
            logits.append(stage_logits)
        return bevs, logits


# ----------------------------------------------------------------------------------------------
# Geometry (completion) branch (dense 3D)
# ----------------------------------------------------------------------------------------------


class ResBlock3d(nnx.Module):
    """y = ReLU(a + conv(ReLU(a))), a = conv(x); both 3^3 convs with bias, padding = dilation."""

    def __init__(self, cin: int, cout: int, *, dilation: int = 1, dtype, rngs: nnx.Rngs):
        self.reduction = _conv(cin, cout, 3, 3, dilation=dilation, dtype=dtype, rngs=rngs)
        self.layer = _conv(cout, cout, 3, 3, dilation=dilation, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        a = self.reduction(x)
        return jax.nn.relu(a + self.layer(jax.nn.relu(a)))


class CompletionHead(nnx.Module):
    """Train-only 2-class (empty / occupied) head: 1x1x1 conv -> ReLU -> 1x1x1 conv."""

    def __init__(self, cin: int, hidden: int, *, dtype, rngs: nnx.Rngs):
        self.hidden = _linear(cin, hidden, dtype=dtype, rngs=rngs)
        self.out = _linear(hidden, 2, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.out(jax.nn.relu(self.hidden(x))).astype(jnp.float32)


def _flatten_z(x: jax.Array) -> jax.Array:
    """(B, X, Y, C * Z) from (B, X, Y, Z, C), channel c * Z + z (the reference's flatten of (C, Z))."""
    b, nx, ny, nz, c = x.shape
    return x.transpose(0, 1, 2, 4, 3).reshape(b, nx, ny, c * nz)


class GeometryBranch(nnx.Module):
    """Dense completion branch on the input occupancy, Geo-Mamba after each stage, z-flattened to BEV.

    in_layer 7^3 stride 2 (symmetric padding 3) + ReLU; stage 1 ResBlock; stages 2, 3 max-pool 2 then ResBlock
    (stage 3 dilation 2). Geo-Mamba replaces each stage's output in series (the next stage, the BEV reductions and
    the heads all see it). No normalisation layers. ``__call__(occupancy (B, X, Y, Z), aux)`` -> (BEV maps at 1/2,
    1/4, 1/8, 2-class logits (B, X/s, Y/s, Z/s, 2) at s = 2, 4, 8 or Nones).
    """

    def __init__(self, config: OccMambaConfig, *, rngs: nnx.Rngs):
        dtype = jnp.dtype(config.compute_dtype)
        c1, c2, c3 = config.geometry_channels
        b1, hidden = config.geometry_bev_channels
        nz = config.grid_shape[2]
        self.dtype = dtype
        self.remat = config.remat
        self.in_layer = _conv(1, c1, 7, 3, stride=2, dtype=dtype, rngs=rngs)
        self.blocks = nnx.List([
            ResBlock3d(c1, c1, dtype=dtype, rngs=rngs),
            ResBlock3d(c1, c2, dtype=dtype, rngs=rngs),
            ResBlock3d(c2, c3, dilation=2, dtype=dtype, rngs=rngs),
        ])
        self.mambas = nnx.List([_mamba_layer(c, config, rngs) for c in (c1, c2, c3)]) if config.geo_mamba else None
        self.reduce1_hidden = _linear(c1 * nz // 2, hidden, dtype=dtype, rngs=rngs)
        self.reduce1_out = _linear(hidden, b1, dtype=dtype, rngs=rngs)
        self.reduce2 = _linear(c2 * nz // 4, hidden, dtype=dtype, rngs=rngs)
        self.heads = (
            nnx.List([CompletionHead(c, h, dtype=dtype, rngs=rngs) for c, h in zip((c1, c2, c3), config.geometry_aux_hidden)])
            if config.aux_heads else None
        )

    def __call__(self, occupancy: jax.Array, aux: bool):
        x = jax.nn.relu(self.in_layer(occupancy[..., None].astype(self.dtype)))
        stages = []
        for k, block in enumerate(self.blocks):
            x = _run(block, self.remat, _max_pool(x) if k else x)
            if self.mambas is not None:
                x = _run(self.mambas[k], self.remat, x.astype(jnp.float32)).astype(self.dtype)
            stages.append(x)
        res1, res2, res3 = stages
        bevs = [
            jax.nn.relu(self.reduce1_out(jax.nn.relu(self.reduce1_hidden(_flatten_z(res1))))),
            jax.nn.relu(self.reduce2(_flatten_z(res2))),
            _flatten_z(res3),
        ]
        logits = [head(s) for head, s in zip(self.heads, stages)] if aux else [None] * 3
        return bevs, logits


# ----------------------------------------------------------------------------------------------
# BEV U-Net with attention fusion (BEVUNetv1 + BEVFusionv1)
# ----------------------------------------------------------------------------------------------


class DoubleConv(nnx.Module):
    """(3x3 conv with bias -> BN2d -> LeakyReLU(0.01)) x 2."""

    def __init__(self, cin: int, cout: int, *, dtype, rngs: nnx.Rngs):
        self.conv1 = _conv(cin, cout, 3, 2, dtype=dtype, rngs=rngs)
        self.norm1 = BatchNorm(cout)
        self.conv2 = _conv(cout, cout, 3, 2, dtype=dtype, rngs=rngs)
        self.norm2 = BatchNorm(cout)

    def __call__(self, x: jax.Array) -> jax.Array:
        x = _leaky(self.norm1(self.conv1(x)), BEV_SLOPE)
        return _leaky(self.norm2(self.conv2(x)), BEV_SLOPE)


class BEVFusion(nnx.Module):
    """Fuses the U-Net map with the two branches' maps: 1x1 adapters to ``channels``, then per input a channel
    attention sigmoid(1x1 conv(global average)); the output is the attention-weighted sum (no concatenation)."""

    def __init__(self, channels: int, sem_channels: int, com_channels: int, *, dtype, rngs: nnx.Rngs):
        self.adapter_sem = _linear(sem_channels, channels, dtype=dtype, rngs=rngs)
        self.adapter_com = _linear(com_channels, channels, dtype=dtype, rngs=rngs)
        self.attention = nnx.List([_linear(channels, channels, dtype=dtype, rngs=rngs) for _ in range(3)])

    def __call__(self, bev: jax.Array, sem: jax.Array, com: jax.Array) -> jax.Array:
        inputs = (bev, self.adapter_sem(sem), self.adapter_com(com))
        return sum(x * jax.nn.sigmoid(att(x.mean(axis=(1, 2), keepdims=True))) for x, att in zip(inputs, self.attention))


class BEVUNet(nnx.Module):
    """U-Net over BEV maps: input BN2d, inc, 4 x (max-pool + double conv) with fusion after the first three,
    4 x (bilinear align-corners up-sampling, cat with the skip, double conv), dropout, 1x1 head.

    ``__call__(x (B, X, Y, Z + point_features), sem, com, dropout_key)`` -> (B, X, Y, classes * Z).
    """

    def __init__(self, config: OccMambaConfig, *, rngs: nnx.Rngs):
        dtype = jnp.dtype(config.compute_dtype)
        nz = config.grid_shape[2]
        chans, ups = config.bev_channels, config.bev_up_channels
        c3 = config.geometry_channels[2]
        com_channels = (config.geometry_bev_channels[0], config.geometry_bev_channels[1], c3 * nz // 8)
        self.dtype = dtype
        self.remat = config.remat
        self.in_norm = BatchNorm(nz + config.point_features)
        self.inc = DoubleConv(nz + config.point_features, chans[0], dtype=dtype, rngs=rngs)
        self.downs = nnx.List([DoubleConv(chans[k], chans[k + 1], dtype=dtype, rngs=rngs) for k in range(4)])
        self.fusions = nnx.List([
            BEVFusion(chans[k + 1], config.semantic_channels[k], com_channels[k], dtype=dtype, rngs=rngs)
            for k in range(3)
        ])
        up_in = [chans[4], *ups[:3]]
        skips = [chans[3], chans[2], chans[1], chans[0]]
        self.ups = nnx.List([DoubleConv(up_in[k] + skips[k], ups[k], dtype=dtype, rngs=rngs) for k in range(4)])
        self.dropout = nnx.Dropout(config.dropout)
        self.head = _linear(ups[3], config.num_classes * nz, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array, sem: list[jax.Array], com: list[jax.Array], dropout_key: jax.Array | None):
        x = _run(self.inc, self.remat, self.in_norm(x.astype(self.dtype)))
        skips = [x]
        for k, down in enumerate(self.downs):
            x = _run(down, self.remat, _max_pool(x))
            if k < 3:
                x = self.fusions[k](x, sem[k].astype(self.dtype), com[k].astype(self.dtype))
                skips.append(x)
        for up, skip in zip(self.ups, reversed(skips)):
            x = _run(up, self.remat, jnp.concatenate([skip, upsample_bilinear_align_corners(x)], axis=-1))
        return self.head(self.dropout(x, rngs=dropout_key))


# ----------------------------------------------------------------------------------------------
# The network
# ----------------------------------------------------------------------------------------------


class OccMambaOutput(NamedTuple):
    """logits float32 (B, X, Y, Z, classes); with ``aux=True`` also, at scales 2, 4, 8:
    semantic: (voxel logits float32 (B, cap_s, classes - 1), target int32 (B, cap_s) in 0..classes-2 / 255) pairs
    for ``losses.occmamba_loss``; completion: 2-class logits float32 (B, X/s, Y/s, Z/s, 2), whose targets are
    ``losses.completion_target`` of the batch's label_1_s."""

    logits: jax.Array
    semantic: tuple[tuple[jax.Array, jax.Array], ...] = ()
    completion: tuple[jax.Array, ...] = ()


class OccMamba(nnx.Module):
    """OccMamba: point VFE -> semantic branch (+ Sem-Mamba), geometry branch (+ Geo-Mamba) -> fused BEV U-Net.

    ``__call__(points, point_mask, occupancy, point_labels=None, *, aux=False, dropout_key=None)``:
    points float (B, P, 4) (x, y, z metres in the LiDAR frame, remission), point_mask bool (B, P), occupancy
    (B, X, Y, Z) 0/1, point_labels int (B, P) in 0..19 (needed for ``aux``) -> ``OccMambaOutput``.
    ``aux=True`` runs the train-only heads (needs ``config.aux_heads``). Training mode needs ``dropout_key``.
    The U-Net input is cat(occupancy with Z as channels, max over z of the VFE voxel features).
    """

    def __init__(self, config: OccMambaConfig, *, rngs: nnx.Rngs):
        self.config = config
        self.preprocess = PointPreprocessor(config, rngs=rngs)
        self.semantic = SemanticBranch(config, rngs=rngs)
        self.geometry = GeometryBranch(config, rngs=rngs)
        self.bev = BEVUNet(config, rngs=rngs)

    def __call__(
        self,
        points: jax.Array,
        point_mask: jax.Array,
        occupancy: jax.Array,
        point_labels: jax.Array | None = None,
        *,
        aux: bool = False,
        dropout_key: jax.Array | None = None,
    ) -> OccMambaOutput:
        config = self.config
        expected = (points.shape[0], *config.grid_shape)
        if occupancy.shape != expected:
            raise ValueError(f"OccMamba: occupancy must have shape {expected}, got {occupancy.shape}")
        if aux and not config.aux_heads:
            raise ValueError("OccMamba: aux=True needs a model built with aux_heads=True")
        if aux and point_labels is None:
            raise ValueError("OccMamba: aux=True needs point_labels for the semantic targets")
        pv = point_voxels(points, point_mask, config)
        features = self.preprocess(points, pv)
        bev_dense = bev_max(features, pv.voxels[1])
        sem_bevs, sem_logits = self.semantic(features, pv, aux)
        com_bevs, com_logits = self.geometry(occupancy, aux)
        x = jnp.concatenate([occupancy.astype(jnp.float32), bev_dense], axis=-1)
        head = self.bev(x, sem_bevs, com_bevs, dropout_key).astype(jnp.float32)
        logits = class_major_logits(head, config.num_classes)
        if not aux:
            return OccMambaOutput(logits)
        semantic = tuple(
            (lg, semantic_target(voxel_majority_label(point_labels, pv.voxels[s], config.num_classes)))
            for lg, s in zip(sem_logits, SEMANTIC_SCALES[1:])
        )
        return OccMambaOutput(logits, semantic, tuple(com_logits))


# ----------------------------------------------------------------------------------------------
# Parameter counts and inference
# ----------------------------------------------------------------------------------------------


def param_count(module: nnx.Module) -> int:
    """Number of trainable parameters (``nnx.Param``; batch statistics are not counted)."""
    return sum(math.prod(x.shape) for x in jax.tree.leaves(nnx.state(module, nnx.Param)))


def param_counts(config: OccMambaConfig) -> dict[str, int]:
    """Parameter counts of ``config``'s network, built abstractly (no memory): per part, ``inference`` (without
    the aux heads) and ``with_aux`` (the training network)."""
    abstract = nnx.eval_shape(lambda: OccMamba(dataclasses.replace(config, aux_heads=True), rngs=nnx.Rngs(0)))
    parts = {name: param_count(getattr(abstract, name)) for name in ("preprocess", "semantic", "geometry", "bev")}
    mamba = sum(param_count(m) for _, m in nnx.iter_modules(abstract) if isinstance(m, MambaLayer))
    heads = sum(param_count(m) for _, m in nnx.iter_modules(abstract) if isinstance(m, (SemanticHead, CompletionHead)))
    total = param_count(abstract)
    return parts | {"mamba": mamba, "aux_heads": heads, "inference": total - heads, "with_aux": total}


def make_predict(config: OccMambaConfig, *, mixed_precision: bool = False):
    """A jitted ``predict(state, batch) -> uint8 (B, X, Y, Z)`` class ids (argmax of the float32 logits).

    state: ``nnx.state`` of an ``OccMamba(config)`` (any mode; inference always runs in eval mode) or its
    ``nnx.to_pure_dict`` (the same result; plain dicts dispatch faster, see ``train_step.plain``). batch: a
    mapping with points, point_mask and occupancy (other keys are ignored). ``mixed_precision`` runs the
    convolutions and linears in bfloat16 (parameters stay float32; Mamba scans, statistics, softmax in float32).
    """
    if mixed_precision:
        config = dataclasses.replace(config, compute_dtype="bfloat16")
    abstract = nnx.eval_shape(lambda: OccMamba(config, rngs=nnx.Rngs(0)))
    abstract.eval()
    graphdef = nnx.graphdef(abstract)

    @jax.jit
    def run(state, points, point_mask, occupancy):
        model = nnx.merge(graphdef, state)
        return jnp.argmax(model(points, point_mask, occupancy).logits, axis=-1).astype(jnp.uint8)

    @functools.wraps(run)
    def predict(state, batch):
        return run(state, batch["points"], batch["point_mask"], batch["occupancy"])

    return predict


if __name__ == "__main__":
    for name, preset in PRESETS.items():
        counts = param_counts(preset())
        print(f"{name}: " + ", ".join(f"{k} {v:,}" for k, v in counts.items()))
