"""LMSCNet and SCONet (design/baselines.md): parameter counts and shapes of the paper presets (abstractly), building
blocks against direct numpy references, and the tiny presets on a reduced grid: a jitted train step whose gradients
reach every parameter (SCONet's dead ones excepted), a short Adam run that learns, and eval-mode inference."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from omega_jax.ssc import kitti, lmscnet, losses, occmamba, registry, sconet, train_step

GRID = (32, 32, 8)
ORIGIN = (0.0, -3.2, -0.8)
BATCH, POINTS = 2, 64
STEPS = 60
# Initialisers drawn with threefry take minutes to compile on a small CPU; the rbg generator gives the same
# distributions in a fraction of that.
KEY = jax.random.key(0, impl="rbg")


def _batch(seed=0):
    """A fixed, learnable batch on GRID: occupied voxels are labelled by their height (1 + z), empty ones 0,
    5 % ignored; the coarse labels are majority-pooled as the data pipeline does."""
    rng = np.random.default_rng(seed)
    occupancy = (rng.random((BATCH, *GRID)) < 0.15).astype(np.uint8)
    label = np.where(occupancy == 1, 1 + np.arange(GRID[2]), 0).astype(np.uint8)
    label[rng.random(label.shape) < 0.05] = kitti.IGNORE
    pyramids = [kitti.label_pyramid(lab) for lab in label]
    batch = dict(
        points=np.zeros((BATCH, POINTS, 4), np.float32), point_mask=np.zeros((BATCH, POINTS), bool),
        occupancy=occupancy, label=label,
    )
    return batch | {f"label_1_{f}": np.stack([p[f] for p in pyramids]) for f in lmscnet.COARSE_SCALES}


# ----------------------------------------------------------------------------------------------
# Paper presets, abstractly
# ----------------------------------------------------------------------------------------------


def _abstract(name, config):
    return nnx.eval_shape(lambda: registry.get_spec(name).module(config, rngs=nnx.Rngs(0)))


def test_paper_parameter_counts():
    count = occmamba.param_count
    lms = _abstract("lmscnet", lmscnet.paper())
    sco = _abstract("sconet", sconet.paper())
    lms_parts = dict(encoder=count(lms.encoder), decoder=count(lms.decoder), head=count(lms.heads[0]))
    sco_parts = {
        name: count(getattr(sco, name))
        for name in ("encoder", "criss_cross_attention", "attention_block_1_8", "attention_block_1_4", "decoder", "seg_head_1_1")
    }
    totals = {name: registry.param_count(registry.get_spec(name), registry.make_config(name, "paper")) for name in ("lmscnet", "sconet")}
    print(f"\nLMSCNet paper: {totals['lmscnet']:,} parameters {lms_parts}")
    print(f"SCONet paper: {totals['sconet']:,} parameters {sco_parts}")
    for name, reference in (("lmscnet", 393_128), ("sconet", 646_043)):
        assert abs(totals[name] - reference) <= 0.01 * reference
    # The layer tables of spec sections 2.8 and 3.9 are matched exactly, part by part.
    assert totals == {"lmscnet": 393_128, "sconet": 646_043}
    assert lms_parts == dict(encoder=221_632, decoder=111_384, head=15_028)
    assert list(sco_parts.values()) == [28_176, 8_101, 57_353, 426_001, 111_384, 15_028]
    for name in ("lmscnet", "sconet"):
        tiny = registry.param_count(registry.get_spec(name), registry.make_config(name, "tiny", grid_shape=GRID))
        print(f"{name} tiny on {GRID}: {tiny:,} parameters")


def _train_forward_shapes(name, config):
    graphdef, state = nnx.split(_abstract(name, config))
    occupancy = jax.ShapeDtypeStruct((1, *config.grid_shape), jnp.uint8)

    def forward(state, occupancy):
        return nnx.merge(graphdef, state)(None, None, occupancy, aux=True)

    return jax.eval_shape(forward, state, occupancy)


@pytest.mark.parametrize("grid", [(256, 256, 32), (64, 64, 32)])
@pytest.mark.parametrize("preset", ["paper", "tiny"])
def test_shapes_by_eval_shape(preset, grid):
    lms = _train_forward_shapes("lmscnet", registry.make_config("lmscnet", preset, grid_shape=grid))
    assert lms.logits.shape == (1, *grid, 20) and lms.logits.dtype == jnp.float32
    assert [c.shape for c in lms.coarse] == [(1, *(n // k for n in grid), 20) for k in (2, 4, 8)]
    sco = _train_forward_shapes("sconet", registry.make_config("sconet", preset, grid_shape=grid))
    assert sco.logits.shape == (1, *grid, 20) and sco.logits.dtype == jnp.float32


def test_registry_and_errors():
    assert registry.get_spec("lmscnet").module is lmscnet.LMSCNet and registry.get_spec("sconet").loss is sconet.loss
    with pytest.raises(ValueError, match="grid_shape"):
        lmscnet.paper(grid_shape=(256, 256, 30))
    with pytest.raises(ValueError, match="cca_reduction"):
        sconet.tiny(cca_reduction=64)
    model = _abstract("lmscnet", lmscnet.tiny(grid_shape=GRID))
    with pytest.raises(ValueError, match="occupancy"):
        model(None, None, jnp.zeros((1, 32, 32, 16), jnp.uint8))
    with pytest.raises(ValueError, match="aux=True"):
        lmscnet.loss(model.config, lmscnet.LMSCNetOutput(jnp.zeros((1, *GRID, 20))), _batch())
    with pytest.raises(ValueError, match="'sconet' has no remat option"):
        train_step.TrainConfig(model="sconet", remat=True)
    assert train_step.model_config(train_step.TrainConfig(model="ssc_rs", remat=True)).remat
    # The paper's ablations through the training config: off or on against the network's own, scan order named.
    ablated = train_step.model_config(train_step.TrainConfig(sem_mamba=False, scan_order="bidirectional"))
    assert not ablated.sem_mamba and ablated.geo_mamba and ablated.scan_order == "bidirectional"
    own = train_step.model_config(train_step.TrainConfig(model="ssc_rs"))
    assert not own.sem_mamba and not own.geo_mamba
    assert train_step.model_config(train_step.TrainConfig(model="ssc_rs", geo_mamba=True)).geo_mamba
    with pytest.raises(ValueError, match="'lmscnet' has no sem_mamba option"):
        train_step.TrainConfig(model="lmscnet", sem_mamba=False)
    with pytest.raises(ValueError, match="scan_order must be raster or bidirectional"):
        train_step.TrainConfig(scan_order="zigzag")


def test_class_weights_are_lmscnets():
    weights = losses.class_weights(lmscnet.CLASS_FREQ)
    np.testing.assert_allclose(weights[[0, 1, 2, 9, 15, 19]], [0.04462, 0.06033, 0.08520, 0.05575, 0.05296, 0.07862], atol=5e-6)


# ----------------------------------------------------------------------------------------------
# Building blocks against direct references
# ----------------------------------------------------------------------------------------------


def _params(module):
    return {path: np.asarray(v[...], np.float64) for path, v in nnx.to_flat_state(nnx.state(module, nnx.Param))}


def test_criss_cross_attention_matches_loop():
    rng = np.random.default_rng(1)
    block = sconet.CrissCrossAttention(16, 8, rngs=nnx.Rngs(0))
    block.gamma[...] = jnp.array([0.7])
    x = rng.normal(size=(2, 5, 6, 16)).astype(np.float32)
    p = _params(block)

    def project(name):
        return x.astype(np.float64) @ p[(name, "kernel")][0, 0] + p[(name, "bias")]

    q, k, v = project("query_conv"), project("key_conv"), project("value_conv")
    expected = np.empty_like(x, np.float64)
    for b in range(2):
        for i in range(5):
            for j in range(6):
                rows = [i2 for i2 in range(5) if i2 != i]  # the X-line without the position itself
                energies = [q[b, i, j] @ k[b, i2, j] for i2 in rows] + [q[b, i, j] @ k[b, i, j2] for j2 in range(6)]
                a = np.exp(np.array(energies) - max(energies))
                a /= a.sum()
                values = [v[b, i2, j] for i2 in rows] + [v[b, i, j2] for j2 in range(6)]
                expected[b, i, j] = 0.7 * (a[:, None] * np.array(values)).sum(0) + x[b, i, j]
    np.testing.assert_allclose(block(jnp.asarray(x)), expected, rtol=1e-5, atol=1e-5)


def test_plane_mlp_matches_numpy():
    rng = np.random.default_rng(2)
    block = sconet.MobileViTv2Attention(3, (4, 5), rngs=nnx.Rngs(0))
    x = rng.normal(size=(2, 4, 5, 6)).astype(np.float32)
    flat = _params(block)
    # Weights far from their N(0, 1e-3^2) init and non-zero biases, so that the comparison has teeth.
    p = {name: (flat[(name, "kernel")] * 1e3, flat[(name, "bias")] + 0.1) for name in ("fc_k", "fc_v", "fc_o")}
    for name, (kernel, bias) in p.items():
        getattr(block, name).kernel[...], getattr(block, name).bias[...] = jnp.asarray(kernel), jnp.asarray(bias)
    expected = np.empty_like(x, np.float64)
    for b in range(2):
        for c in range(6):
            u = x[b, :, :, c].reshape(-1)  # X' slow, Y' fast
            k, v = u @ p["fc_k"][0] + p["fc_k"][1], u @ p["fc_v"][0] + p["fc_v"][1]
            expected[b, :, :, c] = ((k * v) @ p["fc_o"][0] + p["fc_o"][1]).reshape(4, 5)
    np.testing.assert_allclose(block(jnp.asarray(x)), expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("factor", [2, 4, 8])
def test_upsampler_is_pytorchs_transposed_conv(factor):
    """out[o, s i + a - p, s j + b - p] += x[c, i, j] W_torch[c, o, a, b], W_torch[c, o, a, b] = kernel[a, b, o, c]."""
    rng = np.random.default_rng(factor)
    layer = lmscnet.upsample(3, factor, rngs=nnx.Rngs(0))
    (k, s, p), (h, w) = lmscnet._UPSAMPLERS[factor], (3, 4)
    kernel, bias = (np.asarray(v[...], np.float64) for v in (layer.kernel, layer.bias))
    x = rng.normal(size=(1, h, w, 3)).astype(np.float32)
    full = np.zeros(((h - 1) * s + k, (w - 1) * s + k, 3))
    for i in range(h):
        for j in range(w):
            full[s * i: s * i + k, s * j: s * j + k] += np.einsum("c,aboc->abo", x[0, i, j], kernel)
    expected = full[p: p + factor * h, p: p + factor * w] + bias
    assert expected.shape == (factor * h, factor * w, 3)
    np.testing.assert_allclose(layer(jnp.asarray(x))[0], expected, rtol=1e-5, atol=1e-5)


def _conv3d_reference(x, kernel, dilation):
    """Zero-padded 'same' 3D convolution of x (B, X, Y, Z, I) with kernel (3, 3, 3, I, O), one tap at a time."""
    d = dilation
    padded = np.pad(x, ((0, 0), (d, d), (d, d), (d, d), (0, 0)))
    _, nx, ny, nz, _ = x.shape
    return sum(
        padded[:, a * d: a * d + nx, b * d: b * d + ny, c * d: c * d + nz] @ kernel[a, b, c]
        for a in range(3) for b in range(3) for c in range(3)
    )


@pytest.mark.parametrize("dilation", [1, 2, 3])
def test_3d_conv_matches_reference(dilation, monkeypatch):
    """Both paths of the 3D convs, the sum of 2D convolutions (CPU) and XLA's 3D convolution (other backends),
    against a tap-by-tap reference."""
    x = np.random.default_rng(dilation).normal(size=(2, 7, 6, 5, 3)).astype(np.float32)
    layer = lmscnet.conv(3, 4, (3, 3, 3), init="torch", dilation=dilation, rngs=nnx.Rngs(0))
    kernel, bias = (np.asarray(v[...], np.float64) for v in (layer.kernel, layer.bias))
    expected = _conv3d_reference(x.astype(np.float64), kernel, dilation) + bias
    for backend in ("cpu", "gpu"):
        monkeypatch.setattr(jax, "default_backend", lambda: backend)
        np.testing.assert_allclose(layer(jnp.asarray(x)), expected, rtol=1e-5, atol=1e-5)


def test_segmentation_head_matches_numpy():
    """The head in training mode (batch statistics) on a 2D map whose channels are heights, against numpy."""
    x = np.random.default_rng(3).normal(size=(2, 6, 5, 4)).astype(np.float32)
    head = lmscnet.SegmentationHead(3, 5, (1, 2, 3), init="torch", rngs=nnx.Rngs(0))
    p = _params(head)

    def bn(h, branch, k):
        mean, var = h.mean(axis=(0, 1, 2, 3)), h.var(axis=(0, 1, 2, 3))
        return (h - mean) / np.sqrt(var + 1e-5) * p[("aspp", branch, f"bn{k}", "scale")] + p[("aspp", branch, f"bn{k}", "bias")]

    h = np.maximum(_conv3d_reference(x[..., None].astype(np.float64), p[("conv0", "kernel")], 1) + p[("conv0", "bias")], 0)
    branches = []
    for branch, d in enumerate((1, 2, 3)):
        a = np.maximum(bn(_conv3d_reference(h, p[("aspp", branch, "conv1", "kernel")], d), branch, 1), 0)
        branches.append(bn(_conv3d_reference(a, p[("aspp", branch, "conv2", "kernel")], d), branch, 2))
    h = np.maximum(sum(branches) + h, 0)
    expected = _conv3d_reference(h, p[("conv_classes", "kernel")], 1) + p[("conv_classes", "bias")]
    out = head(jnp.asarray(x))
    assert out.shape == (2, 6, 5, 4, 5)
    np.testing.assert_allclose(out, expected, rtol=1e-4, atol=1e-4)


# ----------------------------------------------------------------------------------------------
# Tiny presets on GRID: one jitted train step reused for a short Adam run, then inference
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module", params=["lmscnet", "sconet"])
def trained(request):
    name = request.param
    spec = registry.get_spec(name)
    config = registry.make_config(name, "tiny", grid_shape=GRID, origin=ORIGIN)
    graphdef, params, rest = nnx.split(registry.init_model(spec, config, KEY), nnx.Param, ...)
    optimizer = optax.adam(1e-2)

    @jax.jit
    def step(params, rest, opt_state, batch):
        def objective(params):
            model = nnx.merge(graphdef, params, rest, copy=True)
            total, terms = spec.loss(config, model(batch["points"], batch["point_mask"], batch["occupancy"], aux=True), batch)
            return total, (terms, nnx.state(model, nnx.BatchStat))

        (total, (terms, stats)), grads = jax.value_and_grad(objective, has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), nnx.merge_state(rest, stats), opt_state, total, terms, grads

    batch = _batch()
    state = (params, rest, optimizer.init(params))
    initial_stats = nnx.state(rest, nnx.BatchStat)
    history = []
    for _ in range(STEPS):
        *state, total, terms, grads = step(*state, batch)
        history.append((float(total), grads, terms))
    return dict(name=name, config=config, graphdef=graphdef, state=state, batch=batch, history=history,
                initial_stats=initial_stats)


def _flat_grads(grads):
    return {"/".join(map(str, path)): np.asarray(g[...]) for path, g in nnx.to_flat_state(grads)}


def test_train_step_gradients_and_statistics(trained):
    total, grads, terms = trained["history"][0]
    assert np.isfinite(total) and total > 0
    if trained["name"] == "lmscnet":
        assert sorted(terms) == ["1_1", "1_2", "1_4", "1_8"]
        np.testing.assert_allclose(total, np.mean([float(v) for v in terms.values()]), rtol=1e-6)
    else:
        assert list(terms) == ["1_1"] and float(terms["1_1"]) == total
    first, last = _flat_grads(grads), _flat_grads(trained["history"][-1][1])
    assert all(np.isfinite(g).all() for g in (*first.values(), *last.values()))
    silent = sorted(path for path, g in first.items() if not g.any())
    if trained["name"] == "lmscnet":
        assert silent == []
    else:
        # The reference's dead fc_i rows never learn; the criss-cross projections are silent while gamma is 0
        # (its initial value) and learn once it has moved.
        dead = ["attention_block_1_4/fc_i/bias", "attention_block_1_4/fc_i/kernel",
                "attention_block_1_8/fc_i/bias", "attention_block_1_8/fc_i/kernel"]
        gated = [f"criss_cross_attention/{c}_conv/{p}" for c in ("key", "query", "value") for p in ("bias", "kernel")]
        assert silent == sorted(dead + gated)
        assert sorted(path for path, g in last.items() if not g.any()) == dead
    stats = nnx.state(trained["state"][1], nnx.BatchStat)
    assert all(not np.allclose(a, b) for a, b in zip(jax.tree.leaves(trained["initial_stats"]), jax.tree.leaves(stats)))


def test_short_training_run_learns(trained):
    losses_ = [total for total, _, _ in trained["history"]]
    print(f"\n{trained['name']} tiny: loss {losses_[0]:.3f} -> {losses_[-1]:.3f} in {STEPS} Adam steps")
    assert np.mean(losses_[-5:]) < 0.4 * losses_[0]


def test_eval_mode_predicts_the_training_labels(trained):
    params, rest, _ = trained["state"]
    model = nnx.merge(trained["graphdef"], params, rest)
    model.eval()
    batch = trained["batch"]
    logits = jax.jit(lambda occupancy: model(None, None, occupancy).logits)(batch["occupancy"])
    assert logits.shape == (BATCH, *GRID, 20) and logits.dtype == jnp.float32
    ids, label = np.asarray(registry.logits_to_ids(logits)), batch["label"]
    known = label != kitti.IGNORE
    accuracy = (ids == label)[known].mean()
    print(f"\n{trained['name']} tiny: eval-mode voxel accuracy {accuracy:.3f}")
    assert accuracy > 0.8
