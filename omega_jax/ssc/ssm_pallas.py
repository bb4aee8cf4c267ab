"""Fused selective scan in Pallas (GPU through Triton; interpret mode elsewhere), with its own backward.

Same semantics as ``ssm.selective_scan``. The (batch, length, d_inner, d_state) states never touch
memory: each program owns one batch element, ``block_d`` channels and one chunk of ``chunk``
tokens, keeps its (block_d, d_state) state in registers and walks its chunk ``sub`` tokens at a
time (the inner steps unrolled so their loads issue together). Chunks run in parallel in three
phases, the chunked form of the scan:

  forward   1. each chunk scans from a zero state -> its end state and sum of delta'
            2. the state carried across the chunks (an associative scan in JAX, or one program per
               channel block looping over them: ``chunk_carry``) -> every chunk's start state
            3. each chunk rescans from its true start state and writes y (D skip and SiLU(z) gate
               fused); under differentiation it also saves the state every ``sub`` tokens
  backward  1. each chunk runs the reverse recurrence g_t = C_t dy_t + a_{t+1} g_{t+1} from zero
            2. the same carry from the last chunk -> the gradient entering each chunk
            3. each chunk, ``sub`` tokens at a time from the last, recomputes its states from the
               saved ones, runs the reverse recurrence and forms every gradient (its programs tiled
               over channels on their own: ``grad_block_d``, ``grad_num_warps``); reductions over
               channels (dB, dC) and over time (dA, dD, d delta_bias) are written as per-program
               partial sums and added in JAX, so results are deterministic (no atomics).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

__all__ = ["SEQUENTIAL_CARRY_MAX_CHUNKS", "KernelConfig", "selective_scan_pallas"]

f32 = jnp.float32
ChunkCarry = Literal["auto", "associative", "sequential"]
# "auto" carries sequentially up to this many chunks: with few chunks one launch beats the associative scan's
# many small kernels; with many chunks the few looping programs (batch x d_inner / block_d) fall behind.
SEQUENTIAL_CARRY_MAX_CHUNKS = 512
# The decays exp(delta A) are the kernels' one per-(token, channel, state) transcendental: computed as
# exp2(delta A log2 e) they are one ex2.approx each on the GPU, where exp is libdevice's range-reduced expf.
LOG2E = 1.4426950408889634


@dataclasses.dataclass(frozen=True)
class KernelConfig:
    """Static shape of the kernels. ``length`` is the true sequence length (the input is padded to whole chunks);
    ``chunk_carry`` is resolved ("associative" or "sequential")."""

    length: int
    chunk: int
    sub: int
    block_d: int
    softplus: bool
    has_z: bool
    interpret: bool
    num_warps: int
    chunk_carry: ChunkCarry
    grad_block_d: int
    grad_num_warps: int


# ----------------------------------------------------------------------------------------------
# Per-token pieces shared by the kernels (all on (block_d,) and (block_d, d_state) register values)
# ----------------------------------------------------------------------------------------------


def _softplus(x):
    return jnp.where(x > 20.0, x, jnp.log1p(jnp.exp(jnp.minimum(x, 20.0))))


def _sigmoid(x):
    return 1.0 / (1.0 + jnp.exp(-x))


def _delta(cfg: KernelConfig, delta_ref, bias, t, chunk_index):
    """(delta + bias, delta') of token t of this chunk; delta' = 0 on the padding past ``length``."""
    raw = delta_ref[t, :].astype(f32) + bias
    d = _softplus(raw) if cfg.softplus else raw
    if cfg.length % cfg.chunk:
        d = jnp.where(chunk_index * cfg.chunk + t < cfg.length, d, 0.0)
    return raw, d


def _row(ref, t):
    return ref[t, :].astype(f32)


def _load_sub_block(cfg: KernelConfig, j, k, bias, refs: dict):
    """Every row of sub-block j, loaded before any arithmetic so the loads are in flight together.

    ``refs`` maps names to refs (u, delta, B, C, z, dout); returns one dict per token with the
    same names (delta as delta' and raw = delta + bias) plus ``t``.
    """
    tokens = []
    for s in range(cfg.sub):
        t = j * cfg.sub + s
        row = {name: _row(ref, t) for name, ref in refs.items() if name != "delta"}
        row["raw"], row["delta"] = _delta(cfg, refs["delta"], bias, t, k)
        row["t"] = t
        tokens.append(row)
    return tokens


def _decay(d, A2):
    """exp(delta A) for (block_d,) delta' and A2 = A log2 e of shape (block_d, d_state)."""
    return jnp.exp2(d[:, None] * A2)


def _silu_parts(z):
    sz = _sigmoid(z)
    return z * sz, sz


# ----------------------------------------------------------------------------------------------
# Kernels. Block shapes: sequences (chunk, block_d), B/C rows (chunk, d_state), A (block_d, d_state).
# ----------------------------------------------------------------------------------------------


def _chunk_summary_kernel(cfg, u_ref, delta_ref, bias_ref, A_ref, B_ref, h_end_ref, dsum_ref):
    """Forward phase 1: the chunk's end state from a zero start, and its sum of delta'."""
    k = pl.program_id(2)
    A, bias = A_ref[...].astype(f32), bias_ref[...].astype(f32)
    A2 = A * LOG2E

    def body(j, carry):
        h, dsum = carry
        for tok in _load_sub_block(cfg, j, k, bias, dict(u=u_ref, delta=delta_ref, B=B_ref)):
            d = tok["delta"]
            h = _decay(d, A2) * h + (d * tok["u"])[:, None] * tok["B"][None, :]
            dsum = dsum + d
        return h, dsum

    zeros = jnp.zeros(A.shape, f32), jnp.zeros(bias.shape, f32)
    h, dsum = jax.lax.fori_loop(0, cfg.chunk // cfg.sub, body, zeros)
    h_end_ref[...] = h
    dsum_ref[...] = dsum


def _output_kernel(cfg, save_states, u_ref, delta_ref, bias_ref, A_ref, B_ref, C_ref, D_ref, z_ref, h0_ref,
                   y_ref, *states_ref):
    """Forward phase 3: rescan from the chunk's start state, write y; optionally the state every ``sub`` tokens."""
    k = pl.program_id(2)
    A, bias, Dv = A_ref[...].astype(f32), bias_ref[...].astype(f32), D_ref[...].astype(f32)
    A2 = A * LOG2E
    refs = dict(u=u_ref, delta=delta_ref, B=B_ref, C=C_ref, **(dict(z=z_ref) if cfg.has_z else {}))

    def body(j, h):
        if save_states:
            states_ref[0][j, :, :] = h
        for tok in _load_sub_block(cfg, j, k, bias, refs):
            d, u = tok["delta"], tok["u"]
            h = _decay(d, A2) * h + (d * u)[:, None] * tok["B"][None, :]
            y = jnp.sum(h * tok["C"][None, :], axis=1) + Dv * u
            if cfg.has_z:
                y = y * _silu_parts(tok["z"])[0]
            y_ref[tok["t"], :] = y.astype(y_ref.dtype)
        return h

    jax.lax.fori_loop(0, cfg.chunk // cfg.sub, body, h0_ref[...].astype(f32))


def _reverse_summary_kernel(cfg, dout_ref, z_ref, C_ref, delta_ref, bias_ref, A_ref, q_ref):
    """Backward phase 1: run g_t = C_t dy_t + a_{t+1} g_{t+1} from zero; q = a_first g_first."""
    k = pl.program_id(2)
    A, bias = A_ref[...].astype(f32), bias_ref[...].astype(f32)
    A2 = A * LOG2E
    n_sub = cfg.chunk // cfg.sub
    refs = dict(dout=dout_ref, delta=delta_ref, C=C_ref, **(dict(z=z_ref) if cfg.has_z else {}))

    def body(i, carry):
        for tok in reversed(_load_sub_block(cfg, n_sub - 1 - i, k, bias, refs)):
            dy = tok["dout"] * _silu_parts(tok["z"])[0] if cfg.has_z else tok["dout"]
            g = tok["C"][None, :] * dy[:, None] + carry
            carry = _decay(tok["delta"], A2) * g
        return carry

    q_ref[...] = jax.lax.fori_loop(0, n_sub, body, jnp.zeros(A.shape, f32))


def _gradient_kernel(cfg, u_ref, delta_ref, bias_ref, A_ref, B_ref, C_ref, D_ref, z_ref, dout_ref, states_ref,
                     g_in_ref, du_ref, ddelta_ref, dB_ref, dC_ref, dA_ref, dD_ref, dbias_ref, *dz_ref):
    """Backward phase 3: every gradient of the chunk, ``sub`` tokens at a time from the last."""
    k = pl.program_id(2)
    A, bias, Dv = A_ref[...].astype(f32), bias_ref[...].astype(f32), D_ref[...].astype(f32)
    A2 = A * LOG2E
    n_sub = cfg.chunk // cfg.sub
    refs = dict(u=u_ref, delta=delta_ref, B=B_ref, C=C_ref, dout=dout_ref, **(dict(z=z_ref) if cfg.has_z else {}))

    def body(i, carry):
        G, dA, dD, dbias = carry
        j = n_sub - 1 - i
        tokens = _load_sub_block(cfg, j, k, bias, refs)
        # Recompute the sub-block's states forward from the saved one (kept as unrolled values).
        h = [states_ref[j, :, :]]
        for tok in tokens:
            d = tok["delta"]
            tok["a"] = _decay(d, A2)
            h.append(tok["a"] * h[-1] + (d * tok["u"])[:, None] * tok["B"][None, :])
        for s in reversed(range(cfg.sub)):
            tok = tokens[s]
            t, u, d, a, Bt, Ct, dout = (tok[n] for n in ("t", "u", "delta", "a", "B", "C", "dout"))
            if cfg.has_z:
                silu, sz = _silu_parts(tok["z"])
                y_pre = jnp.sum(h[s + 1] * Ct[None, :], axis=1) + Dv * u
                dz_ref[0][t, :] = (dout * y_pre * sz * (1.0 + tok["z"] * (1.0 - sz))).astype(dz_ref[0].dtype)
                dy = dout * silu
            else:
                dy = dout
            g = Ct[None, :] * dy[:, None] + G
            a_h_g = a * h[s] * g  # a_t h_{t-1} g_t
            Bg = jnp.sum(Bt[None, :] * g, axis=1)
            dd = jnp.sum(A * a_h_g, axis=1) + u * Bg
            if cfg.softplus:
                dd = dd * _sigmoid(tok["raw"])
            if cfg.length % cfg.chunk:
                dd = jnp.where(k * cfg.chunk + t < cfg.length, dd, 0.0)
            du_ref[t, :] = (d * Bg + Dv * dy).astype(du_ref.dtype)
            ddelta_ref[t, :] = dd.astype(ddelta_ref.dtype)
            dB_ref[t, :] = jnp.sum((d * u)[:, None] * g, axis=0)
            dC_ref[t, :] = jnp.sum(h[s + 1] * dy[:, None], axis=0)
            dA = dA + d[:, None] * a_h_g
            dD = dD + u * dy
            dbias = dbias + dd
            G = a * g
        return G, dA, dD, dbias

    init = (g_in_ref[...], jnp.zeros(A.shape, f32), jnp.zeros(bias.shape, f32), jnp.zeros(bias.shape, f32))
    _, dA, dD, dbias = jax.lax.fori_loop(0, n_sub, body, init)
    dA_ref[...] = dA
    dD_ref[...] = dD
    dbias_ref[...] = dbias


def _chunk_carry_kernel(cfg, unroll, reverse, decay_ref, add_ref, init_ref, carried_ref, final_ref):
    """Phase 2 of both passes: the carry across the chunks of one (batch, channel block), in chunk order
    (reverse: from the last). carried[k] = the carry entering chunk k, then carry = decay[k] carry + add[k]:
    forward, add = each chunk's end state from zero and carried = its start state; backward, add = q and
    carried = the gradient entering each chunk from after it. ``unroll`` chunks per step, loaded together."""
    n_chunks = decay_ref.shape[0]

    def body(i, carry):
        ks = [i * unroll + s for s in range(unroll)]
        if reverse:
            ks = [n_chunks - 1 - k for k in ks]
        rows = [(decay_ref[k, :, :], add_ref[k, :, :]) for k in ks]
        for k, (decay, add) in zip(ks, rows):
            carried_ref[k, :, :] = carry
            carry = decay * carry + add
        return carry

    final_ref[...] = jax.lax.fori_loop(0, n_chunks // unroll, body, init_ref[...])


def _combine(earlier, later):
    a_e, b_e = earlier
    a_l, b_l = later
    return a_l * a_e, a_l * b_e + b_l


def _across_chunks(cfg: KernelConfig, decay, add, init, reverse: bool):
    """Phase 2 over (batch, chunks, d_inner, d_state) arrays: (carried, final carry) as ``_chunk_carry_kernel``
    describes, by that kernel (``chunk_carry="sequential"``) or by an associative scan over the chunks in JAX."""
    init = init.astype(f32)
    if cfg.chunk_carry == "associative":
        flip = (lambda x: x[:, ::-1]) if reverse else (lambda x: x)
        a_cum, b_cum = jax.lax.associative_scan(_combine, (flip(decay), flip(add)), axis=1)
        ends = a_cum * init[:, None] + b_cum
        return flip(jnp.concatenate([init[:, None], ends[:, :-1]], axis=1)), ends[:, -1]
    batch, K, d_inner, N = decay.shape
    chunks = pl.BlockSpec((None, K, cfg.block_d, N), lambda b, j: (b, 0, j, 0))
    state = pl.BlockSpec((None, cfg.block_d, N), lambda b, j: (b, j, 0))
    return _launch(
        functools.partial(_chunk_carry_kernel, cfg, _pow2_at_most(K, 4), reverse), cfg, (batch, d_inner // cfg.block_d),
        (decay, add, init), (chunks, chunks, state),
        (jax.ShapeDtypeStruct(decay.shape, f32), jax.ShapeDtypeStruct(init.shape, f32)), (chunks, state),
    )


# ----------------------------------------------------------------------------------------------
# Launch helpers
# ----------------------------------------------------------------------------------------------


class _Specs:
    """BlockSpecs on the grid (batch, channel block j, chunk k)."""

    def __init__(self, cfg: KernelConfig, d_state: int):
        T, BD, N, S = cfg.chunk, cfg.block_d, d_state, cfg.sub
        self.seq = pl.BlockSpec((None, T, BD), lambda b, j, k: (b, k, j))
        self.rows = pl.BlockSpec((None, T, N), lambda b, j, k: (b, k, 0))
        self.A = pl.BlockSpec((BD, N), lambda b, j, k: (j, 0))
        self.vec = pl.BlockSpec((BD,), lambda b, j, k: (j,))
        self.chunk_state = pl.BlockSpec((None, None, BD, N), lambda b, j, k: (b, k, j, 0))
        self.chunk_vec = pl.BlockSpec((None, None, BD), lambda b, j, k: (b, k, j))
        self.sub_states = pl.BlockSpec((None, T // S, BD, N), lambda b, j, k: (b, k, j, 0))
        self.partial_rows = pl.BlockSpec((None, None, T, N), lambda b, j, k: (b, j, k, 0))


def _launch(kernel, cfg: KernelConfig, grid, inputs, in_specs, out_shapes, out_specs):
    params = None
    if not cfg.interpret:
        from jax.experimental.pallas import triton as plgpu

        params = plgpu.CompilerParams(num_warps=cfg.num_warps, num_stages=1)
    return pl.pallas_call(
        kernel, out_shape=out_shapes, grid=grid, in_specs=in_specs, out_specs=out_specs,
        interpret=cfg.interpret, compiler_params=params,
    )(*inputs)


def _shapes(cfg: KernelConfig, u, A):
    batch, padded, d_inner = u.shape
    return batch, padded, d_inner, A.shape[1], padded // cfg.chunk, d_inner // cfg.block_d


def _forward(cfg: KernelConfig, save_states: bool, u, delta, A, B, C, D, z, bias, h0):
    batch, padded, d_inner, N, K, nD = _shapes(cfg, u, A)
    sp, grid = _Specs(cfg, N), (batch, nD, K)
    h_end, dsum = _launch(
        functools.partial(_chunk_summary_kernel, cfg), cfg, grid,
        (u, delta, bias, A, B), (sp.seq, sp.seq, sp.vec, sp.A, sp.rows),
        (jax.ShapeDtypeStruct((batch, K, d_inner, N), f32), jax.ShapeDtypeStruct((batch, K, d_inner), f32)),
        (sp.chunk_state, sp.chunk_vec),
    )
    decay = jnp.exp(A.astype(f32) * dsum[..., None])  # prod of a_t over each chunk
    starts, h_last = _across_chunks(cfg, decay, h_end, h0, reverse=False)
    out_shapes = [jax.ShapeDtypeStruct(u.shape, u.dtype)]
    out_specs = [sp.seq]
    if save_states:
        out_shapes.append(jax.ShapeDtypeStruct((batch, padded // cfg.sub, d_inner, N), f32))
        out_specs.append(sp.sub_states)
    outs = _launch(
        functools.partial(_output_kernel, cfg, save_states), cfg, grid,
        (u, delta, bias, A, B, C, D, z, starts),
        (sp.seq, sp.seq, sp.vec, sp.A, sp.rows, sp.rows, sp.vec, sp.seq, sp.chunk_state),
        tuple(out_shapes), tuple(out_specs),
    )
    states = outs[1] if save_states else None
    return outs[0], h_last, states, decay


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _fused_scan(cfg, u, delta, A, B, C, D, z, bias, h0):
    y, h_last, _, _ = _forward(cfg, False, u, delta, A, B, C, D, z, bias, h0)
    return y, h_last


def _fused_scan_fwd(cfg, u, delta, A, B, C, D, z, bias, h0):
    y, h_last, states, decay = _forward(cfg, True, u, delta, A, B, C, D, z, bias, h0)
    return (y, h_last), (u, delta, A, B, C, D, z, bias, h0, states, decay)


def _fused_scan_bwd(cfg, residuals, cotangents):
    u, delta, A, B, C, D, z, bias, h0, states, decay = residuals
    dout, dh_last = cotangents
    batch, padded, d_inner, N, K, nD = _shapes(cfg, u, A)
    sp, grid = _Specs(cfg, N), (batch, nD, K)
    q = _launch(
        functools.partial(_reverse_summary_kernel, cfg), cfg, grid,
        (dout, z, C, delta, bias, A), (sp.seq, sp.seq, sp.rows, sp.seq, sp.vec, sp.A),
        jax.ShapeDtypeStruct((batch, K, d_inner, N), f32), sp.chunk_state,
    )
    # From the last chunk: G_{k-1} = decay_k G_k + q_k from G_{K-1} = dh_last; g_in[k] = G_k.
    g_in, dh0 = _across_chunks(cfg, decay, q, dh_last, reverse=True)
    # The gradient kernel holds the most per-channel values, so it has its own tiling.
    gcfg = dataclasses.replace(cfg, block_d=cfg.grad_block_d, num_warps=cfg.grad_num_warps)
    nD = d_inner // gcfg.block_d
    sp, grid = _Specs(gcfg, N), (batch, nD, K)
    seq_out = jax.ShapeDtypeStruct(u.shape, u.dtype)
    out_shapes = [
        seq_out, jax.ShapeDtypeStruct(delta.shape, delta.dtype),
        jax.ShapeDtypeStruct((batch, nD, padded, N), f32), jax.ShapeDtypeStruct((batch, nD, padded, N), f32),
        jax.ShapeDtypeStruct((batch, K, d_inner, N), f32),
        jax.ShapeDtypeStruct((batch, K, d_inner), f32), jax.ShapeDtypeStruct((batch, K, d_inner), f32),
    ]
    out_specs = [sp.seq, sp.seq, sp.partial_rows, sp.partial_rows, sp.chunk_state, sp.chunk_vec, sp.chunk_vec]
    if cfg.has_z:
        out_shapes.append(jax.ShapeDtypeStruct(z.shape, z.dtype))
        out_specs.append(sp.seq)
    outs = _launch(
        functools.partial(_gradient_kernel, gcfg), gcfg, grid,
        (u, delta, bias, A, B, C, D, z, dout, states, g_in),
        (sp.seq, sp.seq, sp.vec, sp.A, sp.rows, sp.rows, sp.vec, sp.seq, sp.seq, sp.sub_states, sp.chunk_state),
        tuple(out_shapes), tuple(out_specs),
    )
    du, ddelta, dB, dC, dA, dD, dbias = outs[:7]
    dz = outs[7] if cfg.has_z else jnp.zeros_like(z)
    return (
        du, ddelta, dA.sum((0, 1)).astype(A.dtype), dB.sum(1).astype(B.dtype), dC.sum(1).astype(C.dtype),
        dD.sum((0, 1)).astype(D.dtype), dz, dbias.sum((0, 1)).astype(bias.dtype), dh0.astype(h0.dtype),
    )


_fused_scan.defvjp(_fused_scan_fwd, _fused_scan_bwd)


def _pow2_at_most(n: int, cap: int) -> int:
    """The largest power of two that divides n and is at most cap."""
    p = 1
    while p * 2 <= cap and n % (p * 2) == 0:
        p *= 2
    return p


def _next_pow2(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())


def selective_scan_pallas(
    u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False, *,
    initial_state=None, return_last_state=False, chunk: int = 256, sub: int = 4, block_d: int = 64,
    num_warps: int = 2, grad_block_d: int = 32, grad_num_warps: int = 1, chunk_carry: ChunkCarry = "auto",
    interpret: bool | None = None,
):
    """The fused kernel behind ``selective_scan(..., impl="pallas")``; shapes as there.

    ``chunk`` tokens per program, ``sub`` tokens unrolled per step (and the spacing of the states
    saved for the backward), ``block_d`` channels per program; all powers of two, adjusted down to
    the problem. ``grad_block_d`` and ``grad_num_warps`` tile the backward's gradient kernel on its own:
    it holds the most values per channel, so it runs faster on fewer channels per program, and one warp
    needs no sums across warps. ``chunk_carry`` picks how phase 2 carries the state across the chunks:
    ``"associative"``, a ``jax.lax.associative_scan`` over them (dozens of small XLA kernels), or
    ``"sequential"``, one Pallas program per channel block looping over them (one launch, but only
    batch x d_inner / block_d programs); ``"auto"`` is sequential up to ``SEQUENTIAL_CARRY_MAX_CHUNKS``
    chunks. The defaults are tuned for long sequences (tens of thousands of tokens, hundreds of channels)
    on H100/H200-class GPUs. ``interpret`` defaults to True off GPU (Pallas interpret mode, for tests on CPU).
    """
    batch, length, d_inner = u.shape
    d_state = A.shape[1]
    if chunk_carry not in ("auto", "associative", "sequential"):
        raise ValueError(
            f"selective_scan_pallas: chunk_carry must be 'auto', 'associative' or 'sequential', got {chunk_carry!r}"
        )
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    sub = min(_next_pow2(sub), _next_pow2(length))
    chunk = max(sub, min(_next_pow2(chunk), _next_pow2(length)))
    if chunk_carry == "auto":
        chunk_carry = "sequential" if -(-length // chunk) <= SEQUENTIAL_CARRY_MAX_CHUNKS else "associative"
    cfg = KernelConfig(
        length=length, chunk=chunk, sub=sub, block_d=_pow2_at_most(d_inner, block_d),
        softplus=bool(delta_softplus), has_z=z is not None, interpret=interpret, num_warps=num_warps,
        chunk_carry=chunk_carry, grad_block_d=_pow2_at_most(d_inner, grad_block_d), grad_num_warps=grad_num_warps,
    )
    acc = jnp.promote_types(u.dtype, f32)
    n_pad = _next_pow2(d_state) - d_state  # Triton blocks are powers of two
    l_pad = -length % chunk
    seq_pad = ((0, 0), (0, l_pad), (0, 0))
    rows_pad = ((0, 0), (0, l_pad), (0, n_pad))
    # Padding states get A = -1 and zero B, C, h0: they stay zero and add nothing.
    A_p = jnp.pad(A.astype(f32), ((0, 0), (0, n_pad)), constant_values=-1.0)
    h0 = jnp.zeros((batch, d_inner, d_state), acc) if initial_state is None else initial_state.astype(acc)
    y, h_last = _fused_scan(
        cfg,
        jnp.pad(u, seq_pad), jnp.pad(delta, seq_pad), A_p, jnp.pad(B, rows_pad), jnp.pad(C, rows_pad),
        jnp.zeros((d_inner,), f32) if D is None else D.astype(f32),
        jnp.pad(u if z is None else z, seq_pad),
        jnp.zeros((d_inner,), f32) if delta_bias is None else delta_bias.astype(f32),
        jnp.pad(h0, ((0, 0), (0, 0), (0, n_pad))),
    )
    y = y[:, :length]
    return (y, h_last[..., :d_state]) if return_last_state else y
