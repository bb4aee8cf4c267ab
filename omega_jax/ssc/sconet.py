"""SCONet (AGRNav's perception, Wang et al., ICRA 2024) in Flax NNX, and its loss.

The reference is jmwang0117/AGRNav's ``src/perception/SCONet/network/models``.
SCONet is LMSCNet-SS (the 1:1 head and loss only) with a depthwise-separable encoder, a criss-cross attention on
the 1:8 skip and two "MobileViTv2Attention" blocks on the up-sampled 1:4 and 1:2 maps; decoder and head are
LMSCNet's (``omega_jax.ssc.lmscnet``, reused here). Layouts, modes and the shared call signature are LMSCNet's.

Quirks of the reference code, kept (the paper describes attention; the code computes this):
* The MobileViTv2 blocks are plane MLPs whose weights span a whole (X/4 x Y/4 or X/2 x Y/2) plane, so the model
  is tied to its grid; their fc_i branch is a softmax over a length-1 axis, always 1, and gets zero gradient.
* At initialisation the criss-cross residual scale gamma is 0, so its query/key/value convs get exactly zero
  gradient until gamma moves; the plane MLPs start near zero (weights N(0, 1e-3^2)).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from omega_jax.ssc import losses
from omega_jax.ssc.lmscnet import (
    CLASS_FREQ,
    TINY_WIDTHS,
    Decoder,
    Encoder,
    LMSCNetConfig,
    OccupancyNetwork,
    SegmentationHead,
    conv,
)

__all__ = [
    "SCONetConfig",
    "PRESETS",
    "paper",
    "tiny",
    "SeparableConv",
    "CrissCrossAttention",
    "MobileViTv2Attention",
    "SCONet",
    "SCONetOutput",
    "loss",
]


@dataclasses.dataclass(frozen=True)
class SCONetConfig(LMSCNetConfig):
    """LMSCNet's fields (see ``LMSCNetConfig``) plus the attention widths; defaults are the reference (``paper``,
    646,043 parameters on the 256 x 256 x 32 grid).

    cca_reduction: the criss-cross query/key width is encoder_channels[3] // cca_reduction. mva_hidden: hidden
    widths of the plane MLPs at 1:4 and 1:2 (the reference's d_model 4 and 8).
    """

    cca_reduction: int = 8
    mva_hidden: tuple[int, int] = (4, 8)

    def __post_init__(self):
        super().__post_init__()
        if not 1 <= self.cca_reduction <= self.encoder_channels[3]:
            raise ValueError(
                f"cca_reduction must be in 1..encoder_channels[3] = {self.encoder_channels[3]}, got {self.cca_reduction}"
            )
        if len(self.mva_hidden) != 2 or min(self.mva_hidden) < 1:
            raise ValueError(f"mva_hidden must be two positive widths, got {self.mva_hidden}")


def paper(**overrides) -> SCONetConfig:
    """The reference network."""
    return SCONetConfig(**overrides)


def tiny(**overrides) -> SCONetConfig:
    """LMSCNet's tiny widths; the plane MLPs follow the grid, so on a full grid they still hold ~0.5 M weights."""
    return SCONetConfig(**(TINY_WIDTHS | overrides))


PRESETS: dict[str, Callable[..., SCONetConfig]] = {"paper": paper, "tiny": tiny}


class SeparableConv(nnx.Module):
    """Depthwise 3x3 conv (one filter per channel) then pointwise 1x1 conv, no bias, nothing in between; kaiming."""

    def __init__(self, cin: int, cout: int, *, rngs: nnx.Rngs):
        self.depthwise_conv = conv(cin, cin, (3, 3), init="kaiming", bias=False, groups=cin, rngs=rngs)
        self.pointwise_conv = conv(cin, cout, (1, 1), init="kaiming", bias=False, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.pointwise_conv(self.depthwise_conv(x))


class CrissCrossAttention(nnx.Module):
    """CCNet's criss-cross attention, applied once: y = gamma * out + x on x (B, X, Y, C).

    Each position attends to its X-line (itself excluded, the reference's -inf diagonal) and its Y-line (itself
    included) with one joint softmax over the X + Y energies <q, k>, no 1/sqrt(d) scaling. q, k: 1x1 convs to
    C // reduction; v: 1x1 conv to C; all with bias and kaiming init. gamma starts at 0.
    """

    def __init__(self, channels: int, reduction: int, *, rngs: nnx.Rngs):
        self.query_conv = conv(channels, channels // reduction, (1, 1), init="kaiming", rngs=rngs)
        self.key_conv = conv(channels, channels // reduction, (1, 1), init="kaiming", rngs=rngs)
        self.value_conv = conv(channels, channels, (1, 1), init="kaiming", rngs=rngs)
        self.gamma = nnx.Param(jnp.zeros((1,), jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        q, k, v = self.query_conv(x), self.key_conv(x), self.value_conv(x)
        nx = x.shape[1]
        energy_x = jnp.einsum("bijc,bkjc->bijk", q, k)
        energy_x = jnp.where(jnp.eye(nx, dtype=bool)[:, None, :], -jnp.inf, energy_x)
        energy_y = jnp.einsum("bijc,bikc->bijk", q, k)
        attention = jax.nn.softmax(jnp.concatenate([energy_x, energy_y], axis=-1), axis=-1)
        out = jnp.einsum("bijk,bkjc->bijc", attention[..., :nx], v) + jnp.einsum(
            "bijk,bikc->bijc", attention[..., nx:], v
        )
        return self.gamma[...] * out + x


class MobileViTv2Attention(nnx.Module):
    """The reference's "MobileViTv2Attention", as computed: a per-(sample, channel) plane MLP.

    Each channel plane of x (B, H, W, C), flattened H-major to u of length N = H * W, becomes
    fc_o(fc_k(u) * fc_v(u)) (N -> hidden -> N, weights shared over channels and samples), which replaces x.
    fc_i (N -> 1) is evaluated as in the reference, but its softmax runs over a length-1 axis, so it multiplies by
    exactly 1: it has no effect and zero gradient, and is kept for the parameter count. Linears N(0, 1e-3^2), zero
    bias. ``plane`` (H, W) is baked into the weights.
    """

    def __init__(self, hidden: int, plane: tuple[int, int], *, rngs: nnx.Rngs):
        n = plane[0] * plane[1]
        self.plane = tuple(plane)

        def linear(cin, cout):
            return nnx.Linear(
                cin, cout, kernel_init=nnx.initializers.normal(1e-3), bias_init=nnx.initializers.zeros, rngs=rngs
            )

        self.fc_i, self.fc_k, self.fc_v, self.fc_o = linear(n, 1), linear(n, hidden), linear(n, hidden), linear(hidden, n)

    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        if (h, w) != self.plane:
            raise ValueError(f"MobileViTv2Attention: x must have planes {self.plane}, got {(h, w)}")
        u = x.transpose(0, 3, 1, 2).reshape(b, c, h * w)
        context = jax.nn.softmax(self.fc_i(u), axis=-1) * self.fc_k(u)
        return self.fc_o(self.fc_v(u) * context).reshape(b, c, h, w).transpose(0, 2, 3, 1)


class SCONetOutput(NamedTuple):
    """logits float32 (B, X, Y, Z, classes); SCONet has no train-only outputs."""

    logits: jax.Array


class SCONet(OccupancyNetwork):
    """SCONet: separable encoder -> criss-cross attention on s8 -> LMSCNet decoder with the plane MLPs on the
    up-sampled 1:4 and 1:2 maps -> one 3D head.

    ``__call__(points, point_mask, occupancy, point_labels=None, *, aux=False, dropout_key=None)``
    (``OccupancyNetwork``): occupancy (B, X, Y, Z) 0/1 -> ``SCONetOutput``; ``aux`` changes nothing.
    The plane MLPs (the reference's ``Attention_block_1_8`` and ``_1_4``, named after the scale they up-sample
    from) fix the grid: a model built for one grid_shape runs only on it.
    """

    def __init__(self, config: SCONetConfig, *, rngs: nnx.Rngs):
        self.config = config
        nx, ny, nz = config.grid_shape
        self.encoder = Encoder(nz, config.encoder_channels, lambda a, b: SeparableConv(a, b, rngs=rngs))
        self.criss_cross_attention = CrissCrossAttention(config.encoder_channels[3], config.cca_reduction, rngs=rngs)
        self.attention_block_1_8 = MobileViTv2Attention(config.mva_hidden[0], (nx // 4, ny // 4), rngs=rngs)
        self.attention_block_1_4 = MobileViTv2Attention(config.mva_hidden[1], (nx // 2, ny // 2), rngs=rngs)
        self.decoder = Decoder(config.encoder_channels, nz, rngs=rngs)
        # Unlike LMSCNet, SCONet's weights_init also reaches the 3D convs of the head.
        self.seg_head_1_1 = SegmentationHead(
            config.head_features, config.num_classes, config.head_dilations, init="kaiming", rngs=rngs
        )

    def forward(self, occupancy: jax.Array, aux: bool) -> SCONetOutput:
        s1, s2, s4, s8 = self.encoder(occupancy)
        o1, *_ = self.decoder(
            s1, s2, s4, self.criss_cross_attention(s8),
            refine_1_4=self.attention_block_1_8, refine_1_2=self.attention_block_1_4,
        )
        return SCONetOutput(self.seg_head_1_1(o1))


def loss(config: SCONetConfig, out: SCONetOutput, batch) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The reference objective: the class-weighted CE at 1:1 only (LMSCNet's weights, ``lmscnet.CLASS_FREQ``;
    255 ignored; PyTorch normalisation). The batch's coarse labels are unused. Returns (total, {"1_1"})."""
    term = losses.weighted_cross_entropy(out.logits, batch["label"], losses.class_weights(CLASS_FREQ))
    return term, {"1_1": term}
