"""LMSCNet (Roldao et al., 3DV 2020) in Flax NNX, the building blocks it shares with SCONet, and its loss.

The reference is astra-vision/LMSCNet's ``LMSCNet/models/LMSCNet.py``. The network reads only the occupancy
grid: a 2D U-Net over the (X, Y) plane takes the Z height slices as channels; at each decoder scale a 3x3 conv
squeezes the features to Z/k channels, read back as the Z/k heights of that scale by a dilated 3D-conv head
(20 logits per voxel). 1:1 is the output; 1:2, 1:4, 1:8 are train-only deep supervision.

Layouts are channels-last with the grid axes in the dataset's order: 2D maps (B, X, Y, C), 3D (B, X, Y, Z, C).
This is the reference's computation without its (W, H, D) axis swap; only weight layouts differ. Layer
names follow the reference (``conv_out_scale_1_8``, ``deconv1_8``, ...) so that a checkpoint maps one to one.

Modes: ``model.train()`` (batch statistics in the heads) and ``model.eval()`` (running statistics), as in
``omega_jax.ssc.occmamba``; there is no dropout. Normalisation exists only inside the 3D heads.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax import lax

from omega_jax.ssc import losses
from omega_jax.ssc.sparse import BatchNorm
from omega_jax.ssc.torch_init import torch_bias_init, torch_kernel_init

__all__ = [
    "CLASS_FREQ",
    "COARSE_SCALES",
    "LMSCNetConfig",
    "PRESETS",
    "paper",
    "tiny",
    "conv",
    "upsample",
    "Encoder",
    "Decoder",
    "SegmentationHead",
    "OccupancyNetwork",
    "LMSCNet",
    "LMSCNetOutput",
    "loss",
]

# LMSCNet's hard-coded voxel counts: SSC-RS's vector (losses.SC_CLASS_FREQ) except for the empty class.
CLASS_FREQ = np.concatenate([[5.41773033e9], losses.SC_CLASS_FREQ[1:]])
COARSE_SCALES = (2, 4, 8)
# PyTorch ConvTranspose2d (kernel, stride, padding) of the reference's up-samplers, by factor; all give exactly k x.
_UPSAMPLERS = {2: (6, 2, 2), 4: (4, 4, 0), 8: (8, 8, 0)}


@dataclasses.dataclass(frozen=True)
class LMSCNetConfig:
    """Grid and widths; the defaults are the reference (``paper``, 393,128 parameters on the 256 x 256 x 32 grid).

    grid_shape: (X, Y, Z) voxels of voxel_size metres from origin (the LiDAR frame), each divisible by 8 (three
    2x poolings; Z/8 heights at 1:8). encoder_channels: the four encoder levels (the reference's Z, 1.5 Z, 2 Z,
    2.5 Z). head_features / head_dilations: width and ASPP dilations of the 3D heads.
    """

    grid_shape: tuple[int, int, int] = (256, 256, 32)
    origin: tuple[float, float, float] = (0.0, -25.6, -2.0)
    voxel_size: float = 0.2
    num_classes: int = 20
    encoder_channels: tuple[int, int, int, int] = (32, 48, 64, 80)
    head_features: int = 8
    head_dilations: tuple[int, ...] = (1, 2, 3)

    def __post_init__(self):
        if len(self.grid_shape) != 3 or any(n <= 0 or n % 8 for n in self.grid_shape):
            raise ValueError(f"grid_shape must be three positive multiples of 8, got {self.grid_shape}")
        if len(self.encoder_channels) != 4 or min(self.encoder_channels) < 1:
            raise ValueError(f"encoder_channels must be four positive widths, got {self.encoder_channels}")
        if self.head_features < 1 or not self.head_dilations or min(self.head_dilations) < 1:
            raise ValueError(
                f"head_features must be >= 1 and head_dilations non-empty and >= 1, got {self.head_features}, "
                f"{self.head_dilations}"
            )
        if self.num_classes < 2:
            raise ValueError(f"num_classes must be >= 2, got {self.num_classes}")


TINY_WIDTHS = dict(encoder_channels=(8, 12, 16, 20), head_features=4)


def paper(**overrides) -> LMSCNetConfig:
    """The reference network."""
    return LMSCNetConfig(**overrides)


def tiny(**overrides) -> LMSCNetConfig:
    """The same architecture at small widths for CPU tests (the squeeze widths Z/k follow the grid)."""
    return LMSCNetConfig(**(TINY_WIDTHS | overrides))


PRESETS: dict[str, Callable[..., LMSCNetConfig]] = {"paper": paper, "tiny": tiny}


# ----------------------------------------------------------------------------------------------
# Building blocks (SCONet reuses all of them)
# ----------------------------------------------------------------------------------------------


def _conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None, dimension_numbers=None,
                          feature_group_count=1, **kwargs):
    """``lax.conv_general_dilated`` as nnx.Conv calls it (channels-last dimension numbers, explicit padding pairs);
    on CPU a plain 3D convolution (stride 1, one group) runs as a sum over the kernel's X taps of 2D (Y, Z)
    convolutions with X folded into the batch, because XLA's CPU 3D convolution is slow on these narrow heads.
    Same result, same kernel layout."""
    plain = lhs.ndim == 5 and set(window_strides) == {1} and set(lhs_dilation or (1,)) == {1} and feature_group_count == 1
    if not plain or jax.default_backend() != "cpu":
        return lax.conv_general_dilated(
            lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation, dimension_numbers, feature_group_count,
            **kwargs,
        )
    (left, right), *plane_padding = padding
    dilation = rhs_dilation or (1, 1, 1)
    b, _, ny, nz, c = lhs.shape
    lhs = jnp.pad(lhs, ((0, 0), (left, right), (0, 0), (0, 0), (0, 0)))
    nx = lhs.shape[1] - dilation[0] * (rhs.shape[0] - 1)
    out = sum(
        lax.conv_general_dilated(
            lhs[:, tap * dilation[0]: tap * dilation[0] + nx].reshape(b * nx, ny, nz, c), rhs[tap], (1, 1),
            plane_padding, rhs_dilation=dilation[1:], dimension_numbers=("NHWC", "HWIO", "NHWC"), **kwargs,
        )
        for tap in range(rhs.shape[0])
    )
    return out.reshape(b, nx, *out.shape[1:])


def conv(
    cin: int, cout: int, kernel_size: tuple[int, ...], *, init: str, bias: bool = True, dilation: int = 1,
    groups: int = 1, rngs: nnx.Rngs,
) -> nnx.Conv:
    """A stride-1 convolution over len(kernel_size) spatial axes with PyTorch's symmetric padding dilation * (k // 2).

    init: "kaiming" (the references' ``weights_init``: kaiming-uniform with gain sqrt(2), fan-in, zero bias) or
    "torch" (PyTorch's default, weight and bias U(+-1/sqrt(fan_in))). groups: 1, or cin for a depthwise conv.
    """
    if init not in ("kaiming", "torch"):
        raise ValueError(f"init must be 'kaiming' or 'torch', got {init!r}")
    fan_in = cin // groups * int(np.prod(kernel_size))
    kaiming = init == "kaiming"
    return nnx.Conv(
        cin, cout, kernel_size=kernel_size, padding=tuple((dilation * (k // 2),) * 2 for k in kernel_size),
        kernel_dilation=dilation, feature_group_count=groups, use_bias=bias,
        kernel_init=nnx.initializers.variance_scaling(2.0, "fan_in", "uniform") if kaiming else torch_kernel_init(),
        bias_init=nnx.initializers.zeros if kaiming else torch_bias_init(fan_in),
        conv_general_dilated=_conv_general_dilated, rngs=rngs,
    )


def upsample(channels: int, factor: int, *, rngs: nnx.Rngs) -> nnx.ConvTranspose:
    """The reference's 2D transposed conv (channels -> channels, bias) that up-samples (B, H, W, C) exactly
    ``factor`` (2, 4 or 8) times, with PyTorch's default init.

    PyTorch's padding p is Flax's k - 1 - p on each side; ``transpose_kernel`` gives PyTorch's kernel orientation.
    """
    if factor not in _UPSAMPLERS:
        raise ValueError(f"factor must be one of {sorted(_UPSAMPLERS)}, got {factor}")
    k, s, p = _UPSAMPLERS[factor]
    return nnx.ConvTranspose(
        channels, channels, kernel_size=(k, k), strides=(s, s), padding=((k - 1 - p, k - 1 - p),) * 2,
        transpose_kernel=True, kernel_init=torch_kernel_init(), bias_init=torch_bias_init(channels * k * k),
        rngs=rngs,
    )


class Encoder(nnx.Module):
    """Four levels of two (conv -> ReLU) units, a 2x2 max-pool before levels 2-4.

    ``make_conv(cin, cout)`` builds one 3x3 unit (LMSCNet: a conv with bias; SCONet: a depthwise-separable conv).
    ``__call__(x (B, X, Y, cin))`` -> the skips (s1, s2, s4, s8) at 1:1, 1:2, 1:4, 1:8 with ``channels`` widths.
    """

    def __init__(self, cin: int, channels: tuple[int, ...], make_conv: Callable[[int, int], nnx.Module]):
        widths = (cin, *channels)
        self.blocks = nnx.List([
            nnx.List([make_conv(a, b), make_conv(b, b)]) for a, b in zip(widths[:-1], widths[1:])
        ])

    def __call__(self, x: jax.Array) -> tuple[jax.Array, ...]:
        skips = []
        for level, units in enumerate(self.blocks):
            if level:
                x = nnx.max_pool(x, (2, 2), strides=(2, 2))
            for unit in units:
                x = jax.nn.relu(unit(x))
            skips.append(x)
        return tuple(skips)


class Decoder(nnx.Module):
    """LMSCNet's 2D decoder with its multiscale skips; every scale squeezed to its Z/k heights.

    ``__call__(s1, s2, s4, s8, refine_1_4=None, refine_1_2=None)`` -> (o1, o2, o4, o8), (B, X/k, Y/k, Z/k) at
    k = 1, 2, 4, 8: o8, o4, o2 without activation (they feed the heads and the up-samplers), o1 after ReLU.
    refine_1_4 / refine_1_2 replace the up-sampled 1:8 -> 1:4 and 1:4 -> 1:2 maps before their concatenation
    (SCONet's plane MLPs); the shortcut up-samplers bypass them. Concatenations in the reference's order.
    """

    def __init__(self, encoder_channels: tuple[int, int, int, int], nz: int, *, rngs: nnx.Rngs):
        c1, c2, c3, c4 = encoder_channels
        z2, z4, z8 = nz // 2, nz // 4, nz // 8

        def conv3(cin, cout):
            return conv(cin, cout, (3, 3), init="kaiming", rngs=rngs)

        self.conv_out_scale_1_8 = conv3(c4, z8)
        self.deconv1_8 = upsample(z8, 2, rngs=rngs)
        self.conv1_4 = conv3(z8 + c3, c3)
        self.conv_out_scale_1_4 = conv3(c3, z4)
        self.deconv1_4 = upsample(z4, 2, rngs=rngs)
        self.deconv_1_8__1_2 = upsample(z8, 4, rngs=rngs)
        self.conv1_2 = conv3(z4 + c2 + z8, c2)
        self.conv_out_scale_1_2 = conv3(c2, z2)
        self.deconv1_2 = upsample(z2, 2, rngs=rngs)
        self.deconv_1_4__1_1 = upsample(z4, 4, rngs=rngs)
        self.deconv_1_8__1_1 = upsample(z8, 8, rngs=rngs)
        self.conv1_1 = conv3(z2 + c1 + z4 + z8, nz)

    def __call__(self, s1, s2, s4, s8, refine_1_4=None, refine_1_2=None) -> tuple[jax.Array, ...]:
        def refined(refine, x):
            return x if refine is None else refine(x)

        o8 = self.conv_out_scale_1_8(s8)
        x = jax.nn.relu(self.conv1_4(jnp.concatenate([refined(refine_1_4, self.deconv1_8(o8)), s4], axis=-1)))
        o4 = self.conv_out_scale_1_4(x)
        x = jnp.concatenate([refined(refine_1_2, self.deconv1_4(o4)), s2, self.deconv_1_8__1_2(o8)], axis=-1)
        o2 = self.conv_out_scale_1_2(jax.nn.relu(self.conv1_2(x)))
        x = jnp.concatenate(
            [self.deconv1_2(o2), s1, self.deconv_1_4__1_1(o4), self.deconv_1_8__1_1(o8)], axis=-1
        )
        o1 = jax.nn.relu(self.conv1_1(x))
        return o1, o2, o4, o8


class _ASPPBranch(nnx.Module):
    """BN(conv_d(ReLU(BN(conv_d(h))))) with two 3^3 convs of dilation d, no bias."""

    def __init__(self, features: int, dilation: int, *, init: str, rngs: nnx.Rngs):
        self.conv1 = conv(features, features, (3, 3, 3), init=init, bias=False, dilation=dilation, rngs=rngs)
        self.bn1 = BatchNorm(features)
        self.conv2 = conv(features, features, (3, 3, 3), init=init, bias=False, dilation=dilation, rngs=rngs)
        self.bn2 = BatchNorm(features)

    def __call__(self, h: jax.Array) -> jax.Array:
        return self.bn2(self.conv2(jax.nn.relu(self.bn1(self.conv1(h)))))


class SegmentationHead(nnx.Module):
    """The reference's 3D head: 2D channels read as heights -> conv0 + ReLU -> ASPP (summed dilated branches) +
    residual -> ReLU -> class conv.

    ``__call__(x (B, X', Y', Z'))`` (a 2D map whose channel i is height z = i) -> logits float32
    (B, X', Y', Z', num_classes). BatchNorm with PyTorch's momentum 0.1 and eps 1e-5 over (B, X', Y', Z').
    init: see :func:`conv` (LMSCNet keeps PyTorch's default in the heads, SCONet uses kaiming).
    """

    def __init__(self, features: int, num_classes: int, dilations: tuple[int, ...], *, init: str, rngs: nnx.Rngs):
        self.conv0 = conv(1, features, (3, 3, 3), init=init, rngs=rngs)
        self.aspp = nnx.List([_ASPPBranch(features, d, init=init, rngs=rngs) for d in dilations])
        self.conv_classes = conv(features, num_classes, (3, 3, 3), init=init, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        h = jax.nn.relu(self.conv0(x[..., None]))
        h = jax.nn.relu(sum(branch(h) for branch in self.aspp) + h)
        return self.conv_classes(h)


class OccupancyNetwork(nnx.Module):
    """Base of the networks that read only the occupancy grid (LMSCNet, SCONet): the call signature of
    ``omega_jax.ssc.registry``, ``__call__(points, point_mask, occupancy, point_labels=None, *, aux=False,
    dropout_key=None)``, checks occupancy (B, X, Y, Z) against ``self.config.grid_shape`` and returns
    ``self.forward(occupancy as float32, aux)``. Points, their mask and labels and the dropout key are ignored (no
    dropout in these networks)."""

    config: LMSCNetConfig

    def __call__(
        self,
        points: jax.Array | None,
        point_mask: jax.Array | None,
        occupancy: jax.Array,
        point_labels: jax.Array | None = None,
        *,
        aux: bool = False,
        dropout_key: jax.Array | None = None,
    ):
        grid = tuple(self.config.grid_shape)
        if occupancy.ndim != 4 or tuple(occupancy.shape[1:]) != grid:
            raise ValueError(
                f"{type(self).__name__}: occupancy must have shape (B, {', '.join(map(str, grid))}), got {occupancy.shape}"
            )
        return self.forward(occupancy.astype(jnp.float32), aux)


# ----------------------------------------------------------------------------------------------
# The network and its loss
# ----------------------------------------------------------------------------------------------


class LMSCNetOutput(NamedTuple):
    """logits float32 (B, X, Y, Z, classes) at 1:1; with ``aux=True`` coarse: the train-only logits
    (B, X/k, Y/k, Z/k, classes) at k = 2, 4, 8 (``COARSE_SCALES``), supervised by the batch's label_1_k."""

    logits: jax.Array
    coarse: tuple[jax.Array, ...] = ()


class LMSCNet(OccupancyNetwork):
    """LMSCNet: plain-conv 2D encoder -> multiscale decoder -> one 3D head per scale.

    ``__call__(points, point_mask, occupancy, point_labels=None, *, aux=False, dropout_key=None)``
    (``OccupancyNetwork``): occupancy (B, X, Y, Z) 0/1 -> ``LMSCNetOutput``. ``aux=True`` also runs the coarse
    heads (training); otherwise only the 1:1 head runs.
    """

    def __init__(self, config: LMSCNetConfig, *, rngs: nnx.Rngs):
        self.config = config
        nz = config.grid_shape[2]
        self.encoder = Encoder(nz, config.encoder_channels, lambda a, b: conv(a, b, (3, 3), init="kaiming", rngs=rngs))
        self.decoder = Decoder(config.encoder_channels, nz, rngs=rngs)
        # 1:1, 1:2, 1:4, 1:8; the reference keeps PyTorch's default init in all 3D convs.
        self.heads = nnx.List([
            SegmentationHead(config.head_features, config.num_classes, config.head_dilations, init="torch", rngs=rngs)
            for _ in range(1 + len(COARSE_SCALES))
        ])

    def forward(self, occupancy: jax.Array, aux: bool) -> LMSCNetOutput:
        o1, *coarse_maps = self.decoder(*self.encoder(occupancy))
        logits = self.heads[0](o1)
        coarse = tuple(head(o) for head, o in zip(self.heads[1:], coarse_maps)) if aux else ()
        return LMSCNetOutput(logits, coarse)


def loss(config: LMSCNetConfig, out: LMSCNetOutput, batch) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The reference objective: the mean of the class-weighted CEs at 1:1, 1:2, 1:4, 1:8.

    Each term is ``losses.weighted_cross_entropy`` (PyTorch normalisation by the weights of the non-ignored
    voxels, 255 ignored) with the weights 1 / ln(CLASS_FREQ + 0.001) against the batch's label (B, X, Y, Z) and
    label_1_k. out: the output of a forward pass with ``aux=True``. Returns (total, {"1_1", "1_2", "1_4", "1_8"}).
    """
    if len(out.coarse) != len(COARSE_SCALES):
        raise ValueError("lmscnet.loss: out has no coarse logits; run the model with aux=True")
    weights = losses.class_weights(CLASS_FREQ)
    terms = {"1_1": losses.weighted_cross_entropy(out.logits, batch["label"], weights)}
    terms |= {
        f"1_{k}": losses.weighted_cross_entropy(logits, batch[f"label_1_{k}"], weights)
        for k, logits in zip(COARSE_SCALES, out.coarse)
    }
    return sum(terms.values()) / len(terms), terms
