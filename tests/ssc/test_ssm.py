"""Selective scan, Mamba block and MambaLayer against independent references."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.test_util import check_grads

from omega_jax.ssc import ssm

OPTIONS = ("D", "z", "delta_bias")

# Jitted once per module: eager dispatch of the associative scan's many small ops is slow on CPU.
scan = jax.jit(ssm.selective_scan, static_argnames=("delta_softplus", "chunk_size", "return_last_state", "impl"))
scan_ref = jax.jit(ssm.selective_scan_ref, static_argnames=("delta_softplus", "chunk_size", "return_last_state"))


def jit_module(module):
    """Call an NNX module through jax.jit on its split state."""
    graphdef, state = nnx.split(module)
    forward = jax.jit(lambda state, x: nnx.merge(graphdef, state)(x))
    return lambda x: forward(state, x)


def make_inputs(seed, batch, length, d_inner, d_state, dtype=jnp.float32):
    keys = jax.random.split(jax.random.PRNGKey(seed), 9)
    normal = lambda k, shape: jax.random.normal(k, shape, dtype)  # noqa: E731
    return dict(
        u=normal(keys[0], (batch, length, d_inner)),
        # Positive, so that exp(delta A) <= 1 also without softplus (a decaying state).
        delta=jax.random.uniform(keys[1], (batch, length, d_inner), dtype, 0.05, 1.0),
        A=-jnp.exp(normal(keys[2], (d_inner, d_state))),
        B=normal(keys[3], (batch, length, d_state)),
        C=normal(keys[4], (batch, length, d_state)),
        D=normal(keys[5], (d_inner,)),
        z=normal(keys[6], (batch, length, d_inner)),
        delta_bias=jax.random.uniform(keys[7], (d_inner,), dtype, 0.0, 0.5),
        initial_state=normal(keys[8], (batch, d_inner, d_state)),
    )


def select(inputs, use):
    """Drop the optional inputs not in ``use`` (and the initial state unless asked)."""
    return {k: v for k, v in inputs.items() if k not in OPTIONS + ("initial_state",) or k in use}


def numpy_scan(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False, initial_state=None):
    """float64 loop over time, written from the recurrence independently of the JAX code."""
    u, delta, A, B, C = (np.asarray(x, np.float64) for x in (u, delta, A, B, C))
    if delta_bias is not None:
        delta = delta + np.asarray(delta_bias, np.float64)
    if delta_softplus:
        delta = np.logaddexp(0.0, delta)
    batch, length, d_inner = u.shape
    h = np.zeros((batch, d_inner, A.shape[1])) if initial_state is None else np.asarray(initial_state, np.float64)
    y = np.zeros((batch, length, d_inner))
    for t in range(length):
        h = np.exp(delta[:, t, :, None] * A) * h + (delta[:, t] * u[:, t])[:, :, None] * B[:, t, None, :]
        y[:, t] = np.einsum("bdn,bn->bd", h, C[:, t])
    if D is not None:
        y = y + u * np.asarray(D, np.float64)
    if z is not None:
        zz = np.asarray(z, np.float64)
        y = y * zz / (1.0 + np.exp(-zz))
    return y, h


def rel_err(x, ref):
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return np.max(np.abs(x - ref)) / max(np.max(np.abs(ref)), 1e-30)


# ---------------------------------------------------------------------------------------------
# Values
# ---------------------------------------------------------------------------------------------

SHAPES = [  # (batch, length, d_inner, d_state, chunk sizes)
    (2, 64, 8, 4, (16, 64)),  # length a multiple of the chunk
    (1, 77, 6, 16, (10, 32, 200)),  # uneven lengths, a chunk longer than the sequence
    (3, 129, 4, 3, (128, 7)),
]


@pytest.mark.parametrize("batch,length,d_inner,d_state,chunks", SHAPES)
def test_chunked_equals_full_equals_reference(batch, length, d_inner, d_state, chunks):
    inputs = make_inputs(length, batch, length, d_inner, d_state)
    # Every option on (with softplus) and every option off (without); single options: next test.
    for use, softplus in [((), False), (OPTIONS, True)]:
        kw = select(inputs, use)
        ref = scan_ref(**kw, delta_softplus=softplus)
        np_ref, _ = numpy_scan(**kw, delta_softplus=softplus)
        assert rel_err(ref, np_ref) <= 1e-5
        full = scan(**kw, delta_softplus=softplus, impl="full")
        assert rel_err(full, ref) <= 1e-5, (use, softplus)
        for impl, chunk in itertools.product(("chunked", "chunked_sequential"), chunks):
            out = scan(**kw, delta_softplus=softplus, impl=impl, chunk_size=chunk)
            assert out.shape == (batch, length, d_inner)
            assert rel_err(out, ref) <= 1e-5, (use, softplus, impl, chunk)


def test_each_option_changes_the_output():
    """D, z and delta_bias are really applied (guards against an option silently ignored)."""
    inputs = make_inputs(0, 1, 40, 4, 4)
    base = scan(**select(inputs, ()), delta_softplus=True, impl="chunked", chunk_size=16)
    for option in OPTIONS:
        out = scan(**select(inputs, (option,)), delta_softplus=True, impl="chunked", chunk_size=16)
        np_ref, _ = numpy_scan(**select(inputs, (option,)), delta_softplus=True)
        assert rel_err(out, np_ref) <= 1e-5
        assert rel_err(out, base) > 1e-2, option


@pytest.mark.parametrize("impl", ["full", "chunked", "chunked_sequential", "ref"])
def test_state_continuation(impl):
    inputs = make_inputs(1, 2, 90, 5, 6)
    kw = select(inputs, OPTIONS)
    whole, h_whole = scan(**kw, delta_softplus=True, impl=impl, chunk_size=16, return_last_state=True)
    split = 37
    first = {k: (v[:, :split] if v.ndim == 3 and k != "initial_state" else v) for k, v in kw.items()}
    second = {k: (v[:, split:] if v.ndim == 3 and k != "initial_state" else v) for k, v in kw.items()}
    y1, h1 = scan(**first, delta_softplus=True, impl=impl, chunk_size=16, return_last_state=True)
    y2, h2 = scan(
        **second, delta_softplus=True, impl=impl, chunk_size=16, initial_state=h1, return_last_state=True
    )
    assert rel_err(jnp.concatenate([y1, y2], axis=1), whole) <= 1e-5
    assert rel_err(h2, h_whole) <= 1e-5
    _, np_h = numpy_scan(**kw, delta_softplus=True)
    assert rel_err(h_whole, np_h) <= 1e-5


def test_initial_state_is_used():
    inputs = make_inputs(2, 2, 33, 4, 5)
    kw = select(inputs, OPTIONS)
    with_h0 = scan(**kw, initial_state=inputs["initial_state"], impl="chunked", chunk_size=8)
    np_ref, _ = numpy_scan(**kw, initial_state=inputs["initial_state"])
    assert rel_err(with_h0, np_ref) <= 1e-5
    assert rel_err(with_h0, scan(**kw, impl="chunked", chunk_size=8)) > 1e-3


def test_auto_dispatch():
    assert ssm.choose_impl(1, 1024, 64, 16, backend="cpu") == "chunked_sequential"
    assert ssm.choose_impl(6, 262_144, 32, 16, backend="gpu") == "pallas"
    assert ssm.choose_impl(1, 1024, 64, 16, backend="tpu", budget_bytes=2**30) == "full"
    # The largest OccMamba layer (262,144 tokens, d_inner 32, batch 6) must take the chunked path.
    assert ssm.choose_impl(6, 262_144, 32, 16, backend="tpu", budget_bytes=16 * 2**30) == "chunked"
    inputs = make_inputs(3, 1, 50, 4, 4)
    kw = select(inputs, OPTIONS)
    assert rel_err(scan(**kw, impl="auto"), scan_ref(**kw)) <= 1e-5


def test_bad_input_is_reported():
    inputs = make_inputs(4, 2, 10, 4, 3)
    kw = select(inputs, OPTIONS)
    with pytest.raises(ValueError, match="B must have shape"):
        scan(**{**kw, "B": kw["B"][:, :5]})
    with pytest.raises(ValueError, match="impl"):
        scan(**kw, impl="fast")
    with pytest.raises(ValueError, match="chunk_size"):
        scan(**kw, chunk_size=0)
    with pytest.raises(ValueError, match="u must be"):
        scan(**{**kw, "u": kw["u"][0]})


# ---------------------------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------------------------

GRAD_ARGS = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias", "initial_state")


def scan_loss(fn, weights, **fn_kw):
    def loss(*args):
        kw = dict(zip(GRAD_ARGS, args))
        y, h = fn(**kw, delta_softplus=True, return_last_state=True, **fn_kw)
        return jnp.sum(y * weights) + jnp.sum(jnp.sin(h))

    return loss


@pytest.mark.parametrize(
    "impl,chunk", [("full", 1024), ("chunked", 16), ("chunked", 13), ("chunked_sequential", 16)]
)
def test_gradients_match_reference(impl, chunk):
    inputs = make_inputs(5, 2, 45, 6, 4)
    args = tuple(inputs[k] for k in GRAD_ARGS)
    weights = jax.random.normal(jax.random.PRNGKey(9), inputs["u"].shape)
    argnums = tuple(range(len(GRAD_ARGS)))
    grads = jax.jit(jax.grad(scan_loss(ssm.selective_scan, weights, impl=impl, chunk_size=chunk), argnums))(*args)
    ref = jax.jit(jax.grad(scan_loss(ssm.selective_scan_ref, weights), argnums))(*args)
    for name, g, r in zip(GRAD_ARGS, grads, ref):
        assert np.all(np.isfinite(g)), name
        assert rel_err(g, r) <= 1e-4, name


@pytest.mark.parametrize("impl", ["chunked", "ref"])
def test_check_grads_float64(impl):
    with jax.enable_x64(True):
        inputs = make_inputs(6, 1, 11, 3, 2, dtype=jnp.float64)
        args = tuple(inputs[k] for k in GRAD_ARGS)
        fn = ssm.selective_scan_ref if impl == "ref" else ssm.selective_scan
        kw = {} if impl == "ref" else dict(impl="chunked", chunk_size=4)
        weights = jax.random.normal(jax.random.PRNGKey(1), inputs["u"].shape, jnp.float64)
        check_grads(scan_loss(fn, weights, **kw), args, order=1, modes=("rev",), atol=1e-6, rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# Precision and numerical robustness
# ---------------------------------------------------------------------------------------------


def test_bf16_inputs_close_to_fp32():
    inputs = make_inputs(7, 2, 200, 16, 16)
    kw = select(inputs, OPTIONS)
    ref = scan_ref(**kw, delta_softplus=True)
    low = {k: v.astype(jnp.bfloat16) if k not in ("A", "D", "delta_bias") else v for k, v in kw.items()}
    for impl in ("full", "chunked", "chunked_sequential"):
        out = scan(**low, delta_softplus=True, impl=impl, chunk_size=64)
        assert out.dtype == jnp.bfloat16
        assert rel_err(out, ref) < 1e-2, impl


def test_large_delta_is_finite():
    inputs = make_inputs(8, 1, 300, 8, 16)
    kw = select(inputs, OPTIONS)
    kw["delta"] = jnp.abs(kw["delta"]) * 1e4  # exp(delta A) underflows to 0: a full reset, never NaN
    for impl in ("full", "chunked", "chunked_sequential", "ref"):
        y, h = scan(**kw, delta_softplus=True, impl=impl, chunk_size=64, return_last_state=True)
        assert np.all(np.isfinite(y)) and np.all(np.isfinite(h)), impl
        g = jax.jit(jax.grad(lambda d: scan(**{**kw, "delta": d}, delta_softplus=True, impl=impl).sum()))(
            kw["delta"]
        )
        assert np.all(np.isfinite(g)), impl


@pytest.mark.parametrize("impl", ["chunked", "chunked_sequential"])
def test_memory_of_largest_occmamba_layer(impl):
    """Forward+backward of the chunked scans at 262,144 tokens x d_inner 32 x batch 6 fit 2 GiB of temporaries."""
    batch, length, d_inner, d_state = 6, 262_144, 32, 16
    spec = jax.ShapeDtypeStruct
    seq = spec((batch, length, d_inner), jnp.float32)
    states = spec((batch, length, d_state), jnp.float32)
    vec = spec((d_inner,), jnp.float32)
    args = (seq, seq, spec((d_inner, d_state), jnp.float32), states, states, vec, seq, vec)

    def loss(*a):
        return jnp.sum(ssm.selective_scan(*a, delta_softplus=True, impl=impl, chunk_size=1024))

    compiled = jax.jit(jax.grad(loss, argnums=tuple(range(8)))).lower(*args).compile()
    temp = compiled.memory_analysis().temp_size_in_bytes
    assert temp <= 2 * 2**30, f"temporary memory {temp / 2**30:.2f} GiB"
    # For scale: one (batch, length, d_inner, d_state) fp32 tensor alone is 3 GiB.
    assert batch * length * d_inner * d_state * 4 > temp


# ---------------------------------------------------------------------------------------------
# Mamba block
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mamba():
    return ssm.Mamba(16, d_state=8, chunk_size=16, rngs=nnx.Rngs(0))


def test_mamba_initialisation(mamba):
    assert mamba.d_inner == 32 and mamba.dt_rank == 1
    np.testing.assert_allclose(mamba.A_log[...], np.log(np.tile(np.arange(1, 9), (32, 1))), rtol=1e-6)
    np.testing.assert_array_equal(mamba.D[...], np.ones(32))
    dt = jax.nn.softplus(mamba.dt_bias[...])
    assert np.all(dt >= 1e-3 * (1 - 1e-5)) and np.all(dt <= 0.1 * (1 + 1e-5))
    assert mamba.conv1d.kernel.shape == (4, 1, 32)
    assert np.max(np.abs(mamba.conv1d.kernel[...])) <= 0.5
    for p in (mamba.A_log, mamba.D, mamba.dt_bias):
        assert p[...].dtype == jnp.float32


def test_mamba_shape_jit_and_grad(mamba):
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 40, 16))
    graphdef, params = nnx.split(mamba)
    forward = jax.jit(lambda p, x: nnx.merge(graphdef, p)(x))
    y = forward(params, x)
    assert y.shape == x.shape and np.all(np.isfinite(y))
    np.testing.assert_allclose(y, mamba(x[:, :40]), rtol=1e-5, atol=1e-6)  # eager == jitted
    grads = jax.jit(jax.grad(lambda p: jnp.sum(nnx.merge(graphdef, p)(x) ** 2)))(params)
    leaves = jax.tree.leaves(grads)
    assert leaves and all(np.all(np.isfinite(g)) for g in leaves)
    assert all(np.any(g != 0) for g in leaves)


def test_mamba_is_causal(mamba):
    x = jax.random.normal(jax.random.PRNGKey(1), (1, 40, 16))
    t = 23
    perturbed = x.at[:, t + 1 :].add(jax.random.normal(jax.random.PRNGKey(2), (1, 40 - t - 1, 16)))
    forward = jit_module(mamba)
    y, y_p = forward(x), forward(perturbed)
    np.testing.assert_allclose(y[:, : t + 1], y_p[:, : t + 1], rtol=1e-6, atol=1e-6)
    assert np.max(np.abs(y[:, t + 1 :] - y_p[:, t + 1 :])) > 1e-3


def test_mamba_bf16_compute_close_to_fp32(mamba):
    low = ssm.Mamba(16, d_state=8, chunk_size=16, dtype=jnp.bfloat16, rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.PRNGKey(3), (2, 40, 16))
    assert rel_err(jit_module(low)(x), jit_module(mamba)(x)) < 5e-2


# ---------------------------------------------------------------------------------------------
# MambaLayer (OccMamba's wrapper)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(2, 3, 4, 5, 6), (2, 4, 3, 6)])
def test_raster_order_is_x_fastest(shape):
    x = jnp.arange(np.prod(shape), dtype=jnp.float32).reshape(shape)
    seq = np.asarray(ssm.raster_order(x))
    spatial = shape[1:-1]
    for i, index in enumerate(itertools.product(*[range(s) for s in reversed(spatial)])):
        xyz = tuple(reversed(index))  # the sequence runs x fastest, then y, then z
        np.testing.assert_array_equal(seq[:, i], np.asarray(x)[(slice(None), *xyz)])


def test_instance_norm_matches_numpy():
    x = jax.random.normal(jax.random.PRNGKey(4), (2, 4, 3, 5, 6)) * 3 + 1
    xn = np.asarray(x, np.float64)
    mean = xn.mean(axis=(1, 2, 3), keepdims=True)
    var = xn.var(axis=(1, 2, 3), keepdims=True)
    np.testing.assert_allclose(ssm.instance_norm(x), (xn - mean) / np.sqrt(var + 1e-5), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("order", ["raster", "bidirectional"])
def test_mamba_layer_composes_its_parts(order):
    layer = ssm.MambaLayer(8, scan_order=order, chunk_size=16, rngs=nnx.Rngs(1))
    x = jax.random.normal(jax.random.PRNGKey(5), (2, 4, 3, 5, 8)) * 2 + 0.5
    y = jit_module(layer)(x)
    assert y.shape == x.shape
    # Reference: the same steps written out with numpy reshapes.
    xn = np.asarray(x, np.float64)
    normed = (xn - xn.mean((1, 2, 3), keepdims=True)) / np.sqrt(xn.var((1, 2, 3), keepdims=True) + 1e-5)
    seq = np.transpose(normed, (0, 3, 2, 1, 4)).reshape(2, -1, 8)
    out = np.asarray(jit_module(layer.mamba)(jnp.asarray(seq, jnp.float32)))
    if order == "bidirectional":
        reverse = jit_module(layer.mamba_reverse)(jnp.asarray(seq[:, ::-1], jnp.float32))
        out = 0.5 * (out + np.asarray(reverse)[:, ::-1])
    grid = np.transpose(out.reshape(2, 5, 3, 4, 8), (0, 3, 2, 1, 4))
    expected = grid @ np.asarray(layer.proj.kernel[...]) + np.asarray(layer.proj.bias[...])
    np.testing.assert_allclose(y, expected, rtol=1e-4, atol=1e-5)


def test_mamba_layer_uses_per_sample_statistics():
    layer = ssm.MambaLayer(4, rngs=nnx.Rngs(2))
    x = jax.random.normal(jax.random.PRNGKey(6), (2, 4, 4, 4))
    # Scaling and shifting one sample leaves its output unchanged and the other sample's too.
    scaled = x.at[1].multiply(7.0).at[1].add(3.0)
    forward = jit_module(layer)
    np.testing.assert_allclose(forward(x), forward(scaled), rtol=1e-4, atol=1e-4)


def test_mamba_layer_rejects_bad_input():
    layer = ssm.MambaLayer(4, rngs=nnx.Rngs(3))
    with pytest.raises(ValueError, match="MambaLayer"):
        layer(jnp.zeros((2, 4, 4, 5)))
    with pytest.raises(ValueError, match="scan_order"):
        ssm.MambaLayer(4, scan_order="hilbert", rngs=nnx.Rngs(3))
