"""Mamba-1 selective state-space model: the selective scan, the Mamba block and OccMamba's grid wrapper.

The recurrence (mamba_ssm's ``selective_scan_ref``), per batch b, channel d, state n, time t:

    delta'_t = softplus(delta_t + delta_bias)        (softplus only if asked)
    h_t      = exp(delta'_t A) * h_{t-1} + delta'_t B_t u_t
    y_t      = <C_t, h_t> + D u_t,      y_t *= silu(z_t)  when z is given

Layout is channels-last (batch, length, channels) throughout. The state is accumulated in
float32 (float64 for float64 inputs); bf16 inputs are accepted and the output comes back in the dtype of ``u``.

Implementations (``impl``), all with the same signature and semantics:
  * ``"pallas"``  the fused kernel of ``omega_jax.ssc.ssm_pallas`` (Triton on GPU, interpret mode
                  elsewhere): states stay in registers, its own backward; the default on GPU.
  * ``"full"``    one ``lax.associative_scan`` over the whole length; fastest while the
                  (batch, length, d_inner, d_state) temporaries fit in memory.
  * ``"chunked"`` ``lax.scan`` over chunks of ``chunk_size`` tokens carrying h, an associative scan
                  inside each chunk, the chunk body under ``jax.checkpoint``: memory
                  O(length * d_inner + length / chunk * d_inner * d_state).
  * ``"chunked_sequential"`` the same chunks with a sequential ``lax.scan`` inside: the fastest on
                  CPU, where the associative scan's extra work and memory traffic dominate.
  * ``"ref"``     one sequential ``lax.scan`` over the whole length (the test reference; its
                  backward stores every state).
  * ``"auto"``    ``choose_impl``: by backend and size. This is the one dispatch point.
"""

from __future__ import annotations

import math
from typing import Literal

import jax
import jax.numpy as jnp
from flax import nnx

from omega_jax.ssc.ssm_pallas import selective_scan_pallas
from omega_jax.ssc.torch_init import torch_bias_init, torch_kernel_init

__all__ = [
    "Mamba",
    "MambaLayer",
    "IMPLS",
    "choose_impl",
    "instance_norm",
    "raster_order",
    "selective_scan",
    "selective_scan_ref",
]

ScanImpl = Literal["auto", "pallas", "full", "chunked", "chunked_sequential", "ref"]
IMPLS = ("auto", "pallas", "full", "chunked", "chunked_sequential", "ref")

# The full associative scan keeps about 17 (batch, length, d_inner, d_state) fp32 tensors alive
# for forward+backward (XLA's temporaries on CPU; fewer on GPU).
_FULL_SCAN_LIVE_TENSORS = 17
# Budget for the full scan where the backend reports no memory limit: 4 GiB.
_DEFAULT_FULL_SCAN_BUDGET = 4 * 2**30


# ----------------------------------------------------------------------------------------------
# Dispatch
# ----------------------------------------------------------------------------------------------


def _device_memory_budget() -> int:
    """Bytes the full scan may use: half the default device's memory limit, or 4 GiB if unknown."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - backends without memory stats raise various errors
        stats = None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]) // 2
    return _DEFAULT_FULL_SCAN_BUDGET


def choose_impl(
    batch: int,
    length: int,
    d_inner: int,
    d_state: int,
    *,
    backend: str | None = None,
    budget_bytes: int | None = None,
) -> str:
    """The implementation ``impl="auto"`` runs for these sizes on ``backend`` (default: JAX's).

    GPUs get the fused Pallas kernel. On CPU the sequential scan does far less work than the
    associative one and is faster, so CPU gets checkpointed chunks with a sequential inner scan.
    Other accelerators run the full associative scan while its temporaries fit ``budget_bytes``
    (default: half the device memory), the chunked one beyond.
    """
    backend = backend or jax.default_backend()
    if backend == "gpu":
        return "pallas"
    if backend == "cpu":
        return "chunked_sequential"
    if budget_bytes is None:
        budget_bytes = _device_memory_budget()
    need = _FULL_SCAN_LIVE_TENSORS * batch * length * d_inner * d_state * 4
    return "full" if need <= budget_bytes else "chunked"


def _check_shapes(u, delta, A, B, C, D, z, delta_bias, initial_state) -> None:
    if u.ndim != 3:
        raise ValueError(f"selective_scan: u must be (batch, length, d_inner), got shape {u.shape}")
    batch, length, d_inner = u.shape
    if A.ndim != 2 or A.shape[0] != d_inner:
        raise ValueError(f"selective_scan: A must be (d_inner={d_inner}, d_state), got shape {A.shape}")
    d_state = A.shape[1]
    expected = {
        "delta": (delta, (batch, length, d_inner)),
        "B": (B, (batch, length, d_state)),
        "C": (C, (batch, length, d_state)),
        "D": (D, (d_inner,)),
        "z": (z, (batch, length, d_inner)),
        "delta_bias": (delta_bias, (d_inner,)),
        "initial_state": (initial_state, (batch, d_inner, d_state)),
    }
    for name, (value, shape) in expected.items():
        if value is not None and tuple(value.shape) != shape:
            raise ValueError(f"selective_scan: {name} must have shape {shape}, got {tuple(value.shape)}")


def _accumulation_dtype(u):
    """float32 for float32/bf16/fp16 inputs; float64 inputs (gradient checks) stay float64."""
    return jnp.promote_types(u.dtype, jnp.float32)


def _prologue(u, delta, A, B, C, delta_bias, delta_softplus, initial_state):
    """Cast to the accumulation dtype and discretise delta; returns (u, delta', A, B, C, h0)."""
    acc = _accumulation_dtype(u)
    delta = delta.astype(acc)
    if delta_bias is not None:
        delta = delta + delta_bias.astype(acc)
    if delta_softplus:
        delta = jax.nn.softplus(delta)
    batch, _, d_inner = u.shape
    h0 = (
        jnp.zeros((batch, d_inner, A.shape[1]), acc)
        if initial_state is None
        else initial_state.astype(acc)
    )
    return u.astype(acc), delta, A.astype(acc), B.astype(acc), C.astype(acc), h0


def _epilogue(y, u, D, z):
    """Skip connection D u and the SiLU(z) gate, in y's (accumulation) dtype."""
    if D is not None:
        y = y + u * D.astype(y.dtype)
    if z is not None:
        y = y * jax.nn.silu(z.astype(y.dtype))
    return y


# Block scans: h0 (batch, d_inner, d_state); u, delta (batch, T, d_inner); A (d_inner, d_state);
# B, C (batch, T, d_state), all in the accumulation dtype. Each returns <C_t, h_t> (batch, T,
# d_inner) and h_T.


def _combine(earlier, later):
    """Compose affine maps h -> a h + b: apply ``earlier`` first, then ``later``."""
    a_e, b_e = earlier
    a_l, b_l = later
    return a_l * a_e, a_l * b_e + b_l


def _associative_block(h0, u, delta, A, B, C):
    a = jnp.exp(delta[..., None] * A)  # (batch, T, d_inner, d_state)
    b = (delta * u)[..., None] * B[:, :, None, :]
    a_cum, h_local = jax.lax.associative_scan(_combine, (a, b), axis=1)
    h = a_cum * h0[:, None] + h_local
    return jnp.einsum("btdn,btn->btd", h, C), h[:, -1]


def _sequential_block(h0, u, delta, A, B, C):
    def step(h, xs):
        u_t, d_t, b_t, c_t = xs  # (batch, d_inner) x2, (batch, d_state) x2
        h = jnp.exp(d_t[:, :, None] * A) * h + (d_t * u_t)[:, :, None] * b_t[:, None, :]
        return h, jnp.einsum("bdn,bn->bd", h, c_t)

    h_last, y = jax.lax.scan(step, h0, tuple(jnp.swapaxes(x, 0, 1) for x in (u, delta, B, C)))
    return jnp.swapaxes(y, 0, 1), h_last


def _chunked(block, h0, u, delta, A, B, C, chunk_size):
    """``block`` over consecutive chunks under ``jax.checkpoint``, carrying the state between them."""
    batch, length, d_inner = u.shape
    n_chunks = -(-length // chunk_size)
    pad = n_chunks * chunk_size - length
    if pad:
        # delta' = 0 on the padding gives a = 1, b = 0: the state passes through unchanged.
        widths = ((0, 0), (0, pad), (0, 0))
        u, delta, B, C = (jnp.pad(x, widths) for x in (u, delta, B, C))

    def to_chunks(x):
        return x.reshape(batch, n_chunks, chunk_size, x.shape[-1]).swapaxes(0, 1)

    @jax.checkpoint
    def body(h, xs):
        u_c, delta_c, B_c, C_c = xs
        y, h_last = block(h, u_c, delta_c, A, B_c, C_c)
        return h_last, y

    h_last, y = jax.lax.scan(body, h0, tuple(to_chunks(x) for x in (u, delta, B, C)))
    y = y.swapaxes(0, 1).reshape(batch, n_chunks * chunk_size, d_inner)[:, :length]
    return y, h_last


def selective_scan(
    u,
    delta,
    A,
    B,
    C,
    D=None,
    z=None,
    delta_bias=None,
    delta_softplus: bool = False,
    *,
    chunk_size: int = 1024,
    initial_state=None,
    return_last_state: bool = False,
    impl: ScanImpl = "auto",
):
    """Mamba-1 selective scan.

    Args:
      u, delta, z: (batch, length, d_inner). A: (d_inner, d_state), negative for a decaying state.
      B, C: (batch, length, d_state). D, delta_bias: (d_inner,).
      delta_softplus: apply softplus to delta + delta_bias.
      chunk_size: tokens per chunk of the chunked implementations (the kernel tiles on its own).
      initial_state: (batch, d_inner, d_state) state before the first token (zeros if None).
      return_last_state: also return the state after the last token.
      impl: one of ``IMPLS`` (see the module docstring); ``"auto"`` asks ``choose_impl``.

    Returns:
      y (batch, length, d_inner) in u's dtype, and with ``return_last_state`` the final state
      (batch, d_inner, d_state) in the accumulation dtype (float32 unless the inputs are float64).
    """
    _check_shapes(u, delta, A, B, C, D, z, delta_bias, initial_state)
    if chunk_size < 1:
        raise ValueError(f"selective_scan: chunk_size must be >= 1, got {chunk_size}")
    if impl not in IMPLS:
        raise ValueError(f"selective_scan: impl must be one of {', '.join(IMPLS)}; got {impl!r}")
    batch, length, d_inner = u.shape
    if impl == "auto":
        impl = choose_impl(batch, length, d_inner, A.shape[1])
    if impl == "pallas":
        return selective_scan_pallas(
            u, delta, A, B, C, D, z, delta_bias, delta_softplus,
            initial_state=initial_state, return_last_state=return_last_state,
        )
    u_, delta_, A_, B_, C_, h0 = _prologue(u, delta, A, B, C, delta_bias, delta_softplus, initial_state)
    block = _sequential_block if impl in ("ref", "chunked_sequential") else _associative_block
    if impl in ("ref", "full") or length <= chunk_size:
        y, h_last = block(h0, u_, delta_, A_, B_, C_)
    else:
        y, h_last = _chunked(block, h0, u_, delta_, A_, B_, C_, chunk_size)
    y = _epilogue(y, u_, D, z).astype(u.dtype)
    return (y, h_last) if return_last_state else y


def selective_scan_ref(
    u,
    delta,
    A,
    B,
    C,
    D=None,
    z=None,
    delta_bias=None,
    delta_softplus: bool = False,
    *,
    chunk_size: int = 1024,
    initial_state=None,
    return_last_state: bool = False,
):
    """Sequential reference of ``selective_scan``: one ``lax.scan`` step per token (same signature).

    ``chunk_size`` is accepted for signature compatibility and ignored.
    """
    return selective_scan(
        u, delta, A, B, C, D, z, delta_bias, delta_softplus, chunk_size=chunk_size,
        initial_state=initial_state, return_last_state=return_last_state, impl="ref",
    )


# ----------------------------------------------------------------------------------------------
# Mamba block (mamba_ssm modules/mamba_simple.py, Mamba-1)
# ----------------------------------------------------------------------------------------------


def _inverse_softplus(x):
    return x + jnp.log(-jnp.expm1(-x))


class Mamba(nnx.Module):
    """Mamba-1 block: in_proj -> causal depthwise conv + SiLU -> selective scan gated by SiLU(z) -> out_proj.

    ``__call__(x)``: x (batch, length, d_model) -> (batch, length, d_model). A_log, D and the dt
    bias are float32 parameters; ``dtype`` sets the compute dtype of the projections and the conv.
    """

    def __init__(
        self,
        d_model: int,
        *,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 2,
        dt_rank: int | str = "auto",
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        dt_init_floor: float = 1e-4,
        dt_scale: float = 1.0,
        chunk_size: int = 1024,
        scan_impl: ScanImpl = "auto",
        dtype=jnp.float32,
        rngs: nnx.Rngs,
    ):
        self.d_model = d_model
        self.d_state = d_state
        self.d_inner = expand * d_model
        self.dt_rank = math.ceil(d_model / 16) if dt_rank == "auto" else int(dt_rank)
        self.chunk_size = chunk_size
        self.scan_impl = scan_impl
        d_inner, rank = self.d_inner, self.dt_rank
        linear = dict(use_bias=False, kernel_init=torch_kernel_init(), dtype=dtype, param_dtype=jnp.float32)

        self.in_proj = nnx.Linear(d_model, 2 * d_inner, rngs=rngs, **linear)
        self.conv1d = nnx.Conv(
            d_inner, d_inner, kernel_size=(d_conv,), feature_group_count=d_inner,
            padding=((d_conv - 1, 0),), use_bias=True, kernel_init=torch_kernel_init(),
            bias_init=torch_bias_init(d_conv), dtype=dtype, param_dtype=jnp.float32, rngs=rngs,
        )
        self.x_proj = nnx.Linear(d_inner, rank + 2 * d_state, rngs=rngs, **linear)
        dt_std = rank**-0.5 * dt_scale
        self.dt_proj = nnx.Linear(
            rank, d_inner, use_bias=False, dtype=dtype, param_dtype=jnp.float32, rngs=rngs,
            kernel_init=lambda key, shape, dt: jax.random.uniform(key, shape, dt, -dt_std, dt_std),
        )
        log_dt = jax.random.uniform(rngs.params(), (d_inner,), jnp.float32) * (
            math.log(dt_max) - math.log(dt_min)
        ) + math.log(dt_min)
        dt = jnp.maximum(jnp.exp(log_dt), dt_init_floor)
        self.dt_bias = nnx.Param(_inverse_softplus(dt))
        self.A_log = nnx.Param(jnp.log(jnp.broadcast_to(jnp.arange(1, d_state + 1, dtype=jnp.float32), (d_inner, d_state))))
        self.D = nnx.Param(jnp.ones((d_inner,), jnp.float32))
        self.out_proj = nnx.Linear(d_inner, d_model, rngs=rngs, **linear)

    def __call__(self, x):
        if x.ndim != 3 or x.shape[-1] != self.d_model:
            raise ValueError(f"Mamba: x must be (batch, length, {self.d_model}), got shape {x.shape}")
        xz = self.in_proj(x)
        x_in, z = jnp.split(xz, 2, axis=-1)
        x_in = jax.nn.silu(self.conv1d(x_in))
        dt_low, B, C = jnp.split(self.x_proj(x_in), [self.dt_rank, self.dt_rank + self.d_state], axis=-1)
        delta = self.dt_proj(dt_low)
        A = -jnp.exp(self.A_log[...])
        y = selective_scan(
            x_in, delta, A, B, C, self.D[...], z, self.dt_bias[...], delta_softplus=True,
            chunk_size=self.chunk_size, impl=self.scan_impl,
        )
        return self.out_proj(y)


# ----------------------------------------------------------------------------------------------
# OccMamba's wrapper for feature grids
# ----------------------------------------------------------------------------------------------

ScanOrder = Literal["raster", "bidirectional"]


def raster_order(x):
    """Flatten a grid (batch, X, Y[, Z], C) to (batch, L, C), x fastest, then y, then z (the reference order)."""
    spatial = tuple(range(1, x.ndim - 1))
    x = jnp.transpose(x, (0, *reversed(spatial), x.ndim - 1))
    return x.reshape(x.shape[0], -1, x.shape[-1])


def _unflatten_raster(seq, grid_shape):
    batch, channels = grid_shape[0], seq.shape[-1]
    spatial = grid_shape[1:-1]
    x = seq.reshape(batch, *reversed(spatial), channels)
    n = len(spatial)
    return jnp.transpose(x, (0, *range(n, 0, -1), n + 1))


def instance_norm(x, eps: float = 1e-5):
    """Per-sample, per-channel normalisation over all spatial positions, no affine (InstanceNorm3d)."""
    axes = tuple(range(1, x.ndim - 1))
    x32 = x.astype(jnp.float32)
    mean = x32.mean(axes, keepdims=True)
    var = jnp.square(x32 - mean).mean(axes, keepdims=True)
    return ((x32 - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)


class MambaLayer(nnx.Module):
    """OccMamba's Sem-/Geo-Mamba: instance norm -> raster flatten -> Mamba -> reshape -> 1x1 conv, no residual.

    ``__call__(x)``: x (batch, X, Y, Z, C) or (batch, X, Y, C) -> same shape.
    ``scan_order="raster"`` is the reference (one unidirectional scan, x fastest);
    ``"bidirectional"`` adds a second Mamba over the reversed sequence and averages the two
    (Vim-style, halved to keep the activation scale).
    """

    def __init__(
        self,
        channels: int,
        *,
        scan_order: ScanOrder = "raster",
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 2,
        chunk_size: int = 1024,
        scan_impl: ScanImpl = "auto",
        dtype=jnp.float32,
        rngs: nnx.Rngs,
    ):
        if scan_order not in ("raster", "bidirectional"):
            raise ValueError(f"MambaLayer: scan_order must be 'raster' or 'bidirectional', got {scan_order!r}")
        self.channels = channels
        self.scan_order = scan_order
        mamba = dict(d_state=d_state, d_conv=d_conv, expand=expand, chunk_size=chunk_size,
                     scan_impl=scan_impl, dtype=dtype, rngs=rngs)
        self.mamba = Mamba(channels, **mamba)
        self.mamba_reverse = Mamba(channels, **mamba) if scan_order == "bidirectional" else None
        self.proj = nnx.Linear(
            channels, channels, use_bias=True, kernel_init=torch_kernel_init(),
            bias_init=torch_bias_init(channels), dtype=dtype, param_dtype=jnp.float32, rngs=rngs,
        )

    def __call__(self, x):
        if x.ndim not in (4, 5) or x.shape[-1] != self.channels:
            raise ValueError(
                f"MambaLayer: x must be (batch, X, Y[, Z], {self.channels}), got shape {x.shape}"
            )
        seq = raster_order(instance_norm(x))
        y = self.mamba(seq)
        if self.mamba_reverse is not None:
            y = 0.5 * (y + jnp.flip(self.mamba_reverse(jnp.flip(seq, axis=1)), axis=1))
        return self.proj(_unflatten_raster(y, x.shape))

