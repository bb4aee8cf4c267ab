"""OccMamba / SSC-RS training losses, jit-friendly with fixed shapes.

Logits and probabilities carry the class axis last (channels-last JAX layout); targets are integer class ids with
255 = ignore. Every loss reduces over the whole batch, the way the PyTorch reference does.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.ssc.kitti import IGNORE

__all__ = [
    "IGNORE",
    "SC_CLASS_FREQ",
    "SS_CLASS_FREQ",
    "class_weights",
    "weighted_cross_entropy",
    "lovasz_softmax",
    "ce_lovasz",
    "completion_target",
    "semantic_target",
    "occmamba_loss",
]


# Voxel counts of the completion classes 0..19 over the training set (SSC-RS SC_CLASS_FREQ).
SC_CLASS_FREQ = np.array(
    [7632350044, 15783539, 125136, 118809, 646799, 821951, 262978, 283696, 204750, 61688703, 4502961, 44883650,
     2269923, 56840218, 15719652, 158442623, 2061623, 36970522, 1151988, 334146],
    np.float64,
)  # fmt: skip
# Point counts of the semantic classes 1..19 (SSC-RS SS_CLASS_FREQ); the semantic branch shifts them to 0..18.
SS_CLASS_FREQ = np.array(
    [55437630, 320797, 541736, 2578735, 3274484, 552662, 184064, 78858, 240942562, 17294618, 170599734, 6369672,
     230413074, 101130274, 476491114, 9833174, 129609852, 4506626, 1168181],
    np.float64,
)  # fmt: skip


def class_weights(freq: np.ndarray) -> np.ndarray:
    """float32 (C,) weights 1 / ln(f + 0.001) of raw counts f (SSC-RS uses the counts, not their ratios)."""
    return (1.0 / np.log(np.asarray(freq, np.float64) + 0.001)).astype(np.float32)


def _float(x: jax.Array) -> jax.Array:
    """At least float32 (bf16 logits are promoted; float64 stays, for gradient checks)."""
    return x.astype(jnp.promote_types(x.dtype, jnp.float32))


@functools.partial(jax.jit, static_argnames="ignore_index")
def weighted_cross_entropy(
    logits: jax.Array, target: jax.Array, weights: jax.Array | None = None, ignore_index: int = IGNORE
) -> jax.Array:
    """Scalar mean CE with PyTorch's normalisation: sum_i w[y_i] * nll_i / sum_i w[y_i] over non-ignored i.

    logits: float (..., C); target: int (...); weights: (C,) or None (all 1). 0 when every target is ignored.
    """
    num_classes = logits.shape[-1]
    logits = _float(logits.reshape(-1, num_classes))
    target = target.reshape(-1).astype(jnp.int32)
    valid = (target != ignore_index) & (target >= 0) & (target < num_classes)
    safe = jnp.where(valid, target, 0)
    nll = -jnp.take_along_axis(jax.nn.log_softmax(logits, axis=-1), safe[:, None], axis=-1)[:, 0]
    w = jnp.ones(num_classes, logits.dtype) if weights is None else jnp.asarray(weights, logits.dtype)
    wi = jnp.where(valid, w[safe], 0.0)
    total = wi.sum()
    return jnp.where(total > 0, (wi * nll).sum() / jnp.where(total > 0, total, 1.0), 0.0)


def _packed_keys(errors: jax.Array, fg: jax.Array) -> jax.Array:
    """Integer sort keys of non-negative errors, descending, with the foreground bit in the lowest bit.

    Non-negative floats order like their bit patterns, so one single-operand integer sort (several times faster
    than a key-value sort, on CPU and GPU) gives both the order and, from the low bit, the sorted foreground. The
    error loses its last mantissa bit (a relative 1e-7 in float32).
    """
    itype = jnp.int64 if errors.dtype == jnp.float64 else jnp.int32
    bits = jax.lax.bitcast_convert_type(errors, itype)
    return -((bits & ~itype(1)) | fg.astype(itype))


def _unpack(keys: jax.Array, dtype) -> tuple[jax.Array, jax.Array]:
    bits = -keys
    fg = (bits & 1).astype(dtype)
    return jax.lax.bitcast_convert_type(bits & ~bits.dtype.type(1), dtype), fg


def _jaccard_curve(fg_sorted: jax.Array) -> jax.Array:
    """Jaccard loss of the top-k prefixes, k = 1..N, of foreground flags sorted by descending error (..., N)."""
    gts = fg_sorted.sum(axis=-1, keepdims=True)
    intersection = gts - jnp.cumsum(fg_sorted, axis=-1)
    union = gts + jnp.cumsum(1.0 - fg_sorted, axis=-1)
    return 1.0 - intersection / union


def _sorted_curve(keys: jax.Array, dtype) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Sorted keys, errors in that order, and the Jaccard curve, of one row of packed keys."""
    sorted_keys = jnp.sort(keys)
    sorted_errors, fg_sorted = _unpack(sorted_keys, dtype)
    return sorted_keys, sorted_errors, _jaccard_curve(fg_sorted)


@jax.custom_vjp
def _lovasz_row(errors: jax.Array, fg: jax.Array) -> jax.Array:
    """Lovasz extension of the Jaccard loss of one class: errors >= 0, fg in {0, 1}, float (N,) -> ()."""
    return _lovasz_row_fwd(errors, fg)[0]


def _lovasz_row_fwd(errors, fg):
    # Only the packed keys are kept for the backward pass, which sorts them again: one more sort of N integers,
    # instead of the sorted keys and the Jaccard curve held from the forward pass to the backward for every class.
    keys = _packed_keys(errors, fg)
    _, sorted_errors, jaccard = _sorted_curve(keys, errors.dtype)
    return (sorted_errors * jnp.diff(jaccard, prepend=0.0)).sum(), keys


def _lovasz_row_bwd(keys, g):
    # d loss / d error of the element at sorted position k is jaccard[k] - jaccard[k-1]. Elements with equal
    # keys share their block's mean, a convex combination of the per-order gradients and so a valid subgradient
    # (the reference breaks ties in an arbitrary order). One sort carries each key's position along, the blocks
    # of equal keys are found in sorted order by running max / min, and the gradients go back by that permutation:
    # binary searches of every key (jnp.searchsorted) were a third of a GPU train step.
    dtype = jnp.float64 if keys.dtype == jnp.int64 else jnp.float32
    n = keys.shape[0]
    pos = jnp.arange(n, dtype=jnp.int32)
    sorted_keys, perm = jax.lax.sort((keys, pos), num_keys=1)
    jaccard = _jaccard_curve(_unpack(sorted_keys, dtype)[1])
    padded = jnp.concatenate([jnp.zeros_like(jaccard[:1]), jaccard])
    change = sorted_keys[1:] != sorted_keys[:-1]
    lo = jax.lax.cummax(jnp.where(jnp.concatenate([jnp.ones(1, bool), change]), pos, 0))  # block start
    hi = jax.lax.cummin(jnp.where(jnp.concatenate([change, jnp.ones(1, bool)]), pos + 1, n), reverse=True)  # its end
    grad = (padded[hi] - padded[lo]) / (hi - lo).astype(dtype)
    return g * jnp.zeros(n, dtype).at[perm].set(grad, unique_indices=True), None


_lovasz_row.defvjp(_lovasz_row_fwd, _lovasz_row_bwd)


@functools.partial(jax.jit, static_argnames="ignore_index")
def lovasz_softmax(probs: jax.Array, target: jax.Array, ignore_index: int = IGNORE) -> jax.Array:
    """Scalar Lovasz-softmax (Berman et al.), batch-flattened, mean over the classes present in the target.

    probs: float (..., C) softmax probabilities; target: int (...). Ignored voxels get error 0 and no foreground,
    so they sort last and add exactly nothing: the shape stays fixed. 0 when no class is present.
    """
    num_classes = probs.shape[-1]
    probs = _float(probs.reshape(-1, num_classes))
    target = target.reshape(-1).astype(jnp.int32)
    valid = (target != ignore_index) & (target >= 0) & (target < num_classes)
    fg = (target[None, :] == jnp.arange(num_classes)[:, None]) & valid[None, :]
    fg = fg.astype(probs.dtype)
    errors = jnp.where(valid[None, :], jnp.abs(fg - probs.T), 0.0)
    # One class at a time: the backward pass then holds one class's sort, ranks and curve at once, not all C.
    losses = jax.lax.map(lambda row: _lovasz_row(*row), (errors, jax.lax.stop_gradient(fg)))
    present = fg.sum(axis=1) > 0
    count = present.sum()
    return jnp.where(count > 0, jnp.where(present, losses, 0.0).sum() / jnp.maximum(count, 1), 0.0)


@functools.partial(jax.jit, static_argnames="ignore_index")
def ce_lovasz(logits: jax.Array, target: jax.Array, weights: jax.Array | None = None, ignore_index: int = IGNORE) -> jax.Array:
    """Weighted CE on the logits plus Lovasz-softmax on their softmax; logits (..., C), target (...)."""
    probs = jax.nn.softmax(_float(logits), axis=-1)
    return weighted_cross_entropy(logits, target, weights, ignore_index) + lovasz_softmax(probs, target, ignore_index)


def completion_target(label: jax.Array) -> jax.Array:
    """2-class completion target of a completion label (0..19, 255): 1 for 1..19, 0 for 0, 255 otherwise."""
    label = jnp.asarray(label).astype(jnp.int32)
    return jnp.where(label == 0, 0, jnp.where((label > 0) & (label < 20), 1, IGNORE))


def semantic_target(label: jax.Array) -> jax.Array:
    """19-class semantic-branch target of learning-map labels (0..19): 1..19 -> 0..18, 0 and 255 -> 255."""
    label = jnp.asarray(label).astype(jnp.int32)
    return jnp.where((label > 0) & (label < 20), label - 1, IGNORE)


def occmamba_loss(
    logits: jax.Array,
    target: jax.Array,
    semantic: Sequence[tuple[jax.Array, jax.Array]] = (),
    completion: Sequence[tuple[jax.Array, jax.Array]] = (),
    sc_weights: jax.Array | None = None,
    ss_weights: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The OccMamba objective L = 3 (CE + Lovasz)(output) + sum(semantic stages) + sum(completion stages).

    logits (..., 20) with target (...) in 0..19 / 255 and weights ``sc_weights`` (default: from SC_CLASS_FREQ);
    semantic: (logits (..., 19), target in 0..18 / 255) per stage, weighted by ``ss_weights`` (default: from
    SS_CLASS_FREQ); completion: (logits (..., 2), completion_target) per stage, unweighted.
    Returns (total, {"main", "semantic_k", "completion_k"}) with each term before the factor 3.
    """
    sc = class_weights(SC_CLASS_FREQ) if sc_weights is None else sc_weights
    ss = class_weights(SS_CLASS_FREQ) if ss_weights is None else ss_weights
    terms = {"main": ce_lovasz(logits, target, sc)}
    terms |= {f"semantic_{k}": ce_lovasz(lg, tg, ss) for k, (lg, tg) in enumerate(semantic)}
    terms |= {f"completion_{k}": ce_lovasz(lg, tg) for k, (lg, tg) in enumerate(completion)}
    total = 3.0 * terms["main"] + sum(v for k, v in terms.items() if k != "main")
    return total, terms
