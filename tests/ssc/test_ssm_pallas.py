"""The fused Pallas selective scan against the sequential reference.

On CPU the kernels run in Pallas interpret mode; on a GPU the same tests run them compiled.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from test_ssm import GRAD_ARGS, OPTIONS, make_inputs, numpy_scan, rel_err, scan_loss, scan_ref, select

from omega_jax.ssc import ssm, ssm_pallas

TILINGS = [  # (batch, length, d_inner, d_state, kernel tiling)
    (2, 64, 8, 4, dict(chunk=16, sub=4, block_d=4)),  # several chunks and channel blocks
    (1, 77, 6, 3, dict(chunk=32, sub=8)),  # uneven length, d_state padded to a power of two
    (2, 40, 16, 16, dict(chunk=8, sub=8, block_d=8)),  # one sub-block per chunk
]

STATIC = ("delta_softplus", "return_last_state", "chunk", "sub", "block_d")
fused = jax.jit(ssm_pallas.selective_scan_pallas, static_argnames=STATIC)


@pytest.mark.parametrize("batch,length,d_inner,d_state,tiling", TILINGS)
def test_values_match_reference(batch, length, d_inner, d_state, tiling):
    inputs = make_inputs(length, batch, length, d_inner, d_state)
    for use, softplus in [((), False), (OPTIONS + ("initial_state",), True)]:
        kw = select(inputs, use)
        y, h = fused(**kw, delta_softplus=softplus, return_last_state=True, **tiling)
        ref, h_ref = scan_ref(**kw, delta_softplus=softplus, return_last_state=True)
        np_ref, np_h = numpy_scan(**kw, delta_softplus=softplus)
        assert rel_err(y, ref) <= 1e-5 and rel_err(h, h_ref) <= 1e-5, (use, softplus)
        assert rel_err(y, np_ref) <= 1e-5 and rel_err(h, np_h) <= 1e-5


# The gradient kernel tiled apart from the forward: wider channel blocks than the forward's, and narrower.
GRAD_TILINGS = TILINGS[:2] + [
    (2, 64, 8, 4, dict(chunk=16, sub=4, block_d=4, grad_block_d=8, grad_num_warps=1)),
    (1, 40, 16, 4, dict(chunk=16, sub=4, block_d=16, grad_block_d=4)),
]


@pytest.mark.parametrize("batch,length,d_inner,d_state,tiling", GRAD_TILINGS)
def test_gradients_match_reference(batch, length, d_inner, d_state, tiling):
    inputs = make_inputs(length + 1, batch, length, d_inner, d_state)
    args = tuple(inputs[k] for k in GRAD_ARGS)
    weights = jax.random.normal(jax.random.PRNGKey(3), inputs["u"].shape)
    argnums = tuple(range(len(GRAD_ARGS)))
    kernel = functools.partial(ssm_pallas.selective_scan_pallas, **tiling)
    grads = jax.jit(jax.grad(scan_loss(kernel, weights), argnums))(*args)
    ref = jax.jit(jax.grad(scan_loss(ssm.selective_scan_ref, weights), argnums))(*args)
    for name, g, r in zip(GRAD_ARGS, grads, ref):
        assert g.shape == r.shape and g.dtype == r.dtype, name
        assert rel_err(g, r) <= 1e-5, name


@pytest.mark.parametrize("length,chunk", [(128, 16), (77, 16)])  # 8 chunks (carried 4 at a time); 5, one at a time
def test_chunk_carries_agree(length, chunk):
    inputs = make_inputs(length + 2, 2, length, 8, 4)
    args = tuple(inputs[k] for k in GRAD_ARGS)
    weights = jax.random.normal(jax.random.PRNGKey(5), inputs["u"].shape)
    argnums = tuple(range(len(GRAD_ARGS)))
    ref = jax.jit(jax.grad(scan_loss(ssm.selective_scan_ref, weights), argnums))(*args)
    kw = select(inputs, OPTIONS + ("initial_state",))
    y_ref, h_ref = scan_ref(**kw, delta_softplus=True, return_last_state=True)
    for carry in ("associative", "sequential"):
        tiling = dict(chunk=chunk, sub=4, block_d=4, chunk_carry=carry)
        y, h = jax.jit(functools.partial(ssm_pallas.selective_scan_pallas, delta_softplus=True, return_last_state=True,
                                         **tiling))(**kw)  # fmt: skip
        assert rel_err(y, y_ref) <= 1e-5 and rel_err(h, h_ref) <= 1e-5, carry
        kernel = functools.partial(ssm_pallas.selective_scan_pallas, **tiling)
        grads = jax.jit(jax.grad(scan_loss(kernel, weights), argnums))(*args)
        for name, g, r in zip(GRAD_ARGS, grads, ref):
            assert rel_err(g, r) <= 1e-5, (carry, name)


def test_auto_carries_sequentially_over_few_chunks(monkeypatch):
    kw = select(make_inputs(15, 1, 64, 8, 4), ())  # 4 chunks of 16
    fn = functools.partial(ssm_pallas.selective_scan_pallas, chunk=16, block_d=4)

    def kernels(**extra):  # the forward's Pallas launches: 3 with the sequential carry's, else 2
        return str(jax.make_jaxpr(functools.partial(fn, **extra))(**kw)).count("pallas_call")

    assert kernels(chunk_carry="sequential") == 3 and kernels(chunk_carry="associative") == 2
    assert kernels() == 3
    monkeypatch.setattr(ssm_pallas, "SEQUENTIAL_CARRY_MAX_CHUNKS", 3)
    assert kernels() == 2


def test_an_unknown_chunk_carry_is_refused():
    kw = select(make_inputs(14, 1, 16, 4, 4), ())
    with pytest.raises(ValueError, match="chunk_carry"):
        ssm_pallas.selective_scan_pallas(**kw, chunk_carry="parallel")


def test_gradients_without_optional_inputs():
    inputs = make_inputs(11, 1, 30, 8, 4)
    kw = select(inputs, ())
    names = ("u", "delta", "A", "B", "C")

    def loss(fn, *args):
        return jnp.sum(jnp.cos(fn(**dict(zip(names, args)))))

    args = tuple(kw[k] for k in names)
    kernel = functools.partial(ssm_pallas.selective_scan_pallas, chunk=8, sub=4)
    grads = jax.jit(jax.grad(functools.partial(loss, kernel), tuple(range(5))))(*args)
    ref = jax.jit(jax.grad(functools.partial(loss, ssm.selective_scan_ref), tuple(range(5))))(*args)
    for name, g, r in zip(names, grads, ref):
        assert rel_err(g, r) <= 1e-5, name


def test_bf16_inputs_and_large_delta():
    inputs = make_inputs(12, 2, 64, 16, 16)
    kw = select(inputs, OPTIONS)
    ref = scan_ref(**kw, delta_softplus=True)
    low = {k: v.astype(jnp.bfloat16) if k not in ("A", "D", "delta_bias") else v for k, v in kw.items()}
    out = fused(**low, delta_softplus=True, chunk=16)
    assert out.dtype == jnp.bfloat16
    assert rel_err(out, ref) < 1e-2
    big = {**kw, "delta": kw["delta"] * 1e4}
    y = fused(**big, delta_softplus=True, chunk=16)
    g = jax.jit(jax.grad(lambda d: jnp.sum(ssm_pallas.selective_scan_pallas(**{**big, "delta": d}, chunk=16))))(
        big["delta"]
    )
    assert np.all(np.isfinite(y)) and np.all(np.isfinite(g))


def test_dispatch_and_mamba_block_use_the_kernel():
    inputs = make_inputs(13, 1, 24, 8, 4)
    kw = select(inputs, OPTIONS)
    via_dispatch = jax.jit(functools.partial(ssm.selective_scan, impl="pallas", delta_softplus=True))(**kw)
    assert rel_err(via_dispatch, scan_ref(**kw, delta_softplus=True)) <= 1e-5
    kernel_block = ssm.Mamba(8, d_state=4, scan_impl="pallas", rngs=nnx.Rngs(0))
    ref_block = ssm.Mamba(8, d_state=4, scan_impl="ref", rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.PRNGKey(4), (2, 24, 8))
    assert rel_err(kernel_block(x), ref_block(x)) <= 1e-5
