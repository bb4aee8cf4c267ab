"""OccMamba network: parameter counts and shapes of the paper preset (abstractly), building blocks against direct
references, and the tiny preset on a reduced grid: a jitted train step (loss, gradients, batch statistics),
determinism and inference."""

from collections import Counter

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from omega_jax.ssc import data, kitti, occmamba, registry

GRID = (32, 32, 8)
ORIGIN = (0.0, -3.2, -0.8)
BATCH, POINTS = 2, 256


def _tiny_config(**overrides):
    return occmamba.tiny(grid_shape=GRID, origin=ORIGIN, **overrides)


def _batch(config, seed=0):
    """A data-pipeline-shaped batch on the reduced grid: padded points with a mask, occupancy, labels, pyramid."""
    rng = np.random.default_rng(seed)
    lo = np.asarray(config.origin)
    extent = config.voxel_size * np.asarray(config.grid_shape)
    xyz = lo + (0.01 + 0.98 * rng.random((BATCH, POINTS, 3))) * extent
    points = np.concatenate([xyz, rng.random((BATCH, POINTS, 1))], axis=-1).astype(np.float32)
    point_mask = np.arange(POINTS)[None] < np.array([[200], [POINTS]])
    points[~point_mask] = 0.0
    point_labels = np.where(point_mask, rng.integers(0, 20, (BATCH, POINTS)), kitti.IGNORE).astype(np.uint8)
    label = rng.integers(0, 20, (BATCH, *config.grid_shape)).astype(np.uint8)
    label[rng.random(label.shape) < 0.1] = kitti.IGNORE
    batch = dict(
        points=points, point_mask=point_mask, point_labels=point_labels, label=label,
        occupancy=(rng.random((BATCH, *config.grid_shape)) < 0.1).astype(np.uint8),
    )
    pyramids = [kitti.label_pyramid(lab) for lab in label]
    batch |= {f"label_1_{f}": np.stack([p[f] for p in pyramids]) for f in (2, 4, 8)}
    return batch


def _batch_struct(config, batch_size=1, max_points=100_000):
    shapes = dict(
        points=((batch_size, max_points, 4), jnp.float32), point_mask=((batch_size, max_points), jnp.bool_),
        occupancy=((batch_size, *config.grid_shape), jnp.uint8), point_labels=((batch_size, max_points), jnp.uint8),
    )
    return {k: jax.ShapeDtypeStruct(s, d) for k, (s, d) in shapes.items()}


# ----------------------------------------------------------------------------------------------
# Paper preset, abstractly
# ----------------------------------------------------------------------------------------------


def test_paper_parameter_counts():
    counts = occmamba.param_counts(occmamba.paper())
    assert abs(counts["inference"] - 23.76e6) <= 0.01 * 23.76e6
    assert abs(counts["with_aux"] - 23.79e6) <= 0.01 * 23.79e6
    # design/occmamba.md 1.8, counted from the reference's layer definitions (Mamba layers inside their branch).
    assert counts["preprocess"] == 3_936
    assert counts["semantic"] == 1_417_024 + 32_761 + 673_344
    assert counts["geometry"] == 300_960 + 3_574 + 51_408
    assert counts["bev"] == 21_311_232
    assert counts["mamba"] == 51_408 + 673_344
    assert counts["aux_heads"] == 32_761 + 3_574


def test_ablation_and_scan_order_flags():
    base = occmamba.param_counts(occmamba.paper())
    no_sem = occmamba.param_counts(occmamba.paper(sem_mamba=False))
    no_geo = occmamba.param_counts(occmamba.paper(geo_mamba=False))
    assert base["inference"] - no_sem["inference"] == 673_344
    assert base["inference"] - no_geo["inference"] == 51_408
    bidirectional = occmamba.param_counts(occmamba.paper(scan_order="bidirectional"))
    assert bidirectional["mamba"] > base["mamba"]
    tiny = occmamba.param_counts(occmamba.tiny())
    assert 100_000 <= tiny["with_aux"] <= 1_000_000


def test_paper_shapes_by_eval_shape():
    config = occmamba.paper()
    abstract = nnx.eval_shape(lambda: occmamba.OccMamba(config, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(abstract)
    batch = _batch_struct(config)

    def train_forward(state, batch):
        model = nnx.merge(graphdef, state)
        return model(batch["points"], batch["point_mask"], batch["occupancy"], batch["point_labels"], aux=True,
                     dropout_key=jax.random.key(0))

    out = jax.eval_shape(train_forward, state, batch)
    assert out.logits.shape == (1, 256, 256, 32, 20) and out.logits.dtype == jnp.float32
    capacities = (100_000, 32_768, 4_096)  # min(points, cells) at scales 2, 4, 8
    for (logits, target), cap in zip(out.semantic, capacities):
        assert logits.shape == (1, cap, 19) and target.shape == (1, cap)
    assert [c.shape for c in out.completion] == [(1, 128, 128, 16, 2), (1, 64, 64, 8, 2), (1, 32, 32, 4, 2)]
    for mixed in (False, True):
        ids = jax.eval_shape(occmamba.make_predict(config, mixed_precision=mixed), state, batch)
        assert ids.shape == (1, 256, 256, 32) and ids.dtype == jnp.uint8


def _equations(jaxpr):
    for eqn in jaxpr.eqns:
        yield eqn
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            yield from _equations(sub)


def test_mixed_precision_runs_convolutions_in_bf16_and_scans_in_fp32():
    config = occmamba.tiny()  # full grid: only traced
    abstract = nnx.eval_shape(lambda: occmamba.OccMamba(config, rngs=nnx.Rngs(0)))
    batch = _batch_struct(config, max_points=1024)
    jaxpr = jax.make_jaxpr(occmamba.make_predict(config, mixed_precision=True))(nnx.state(abstract), batch)
    eqns = list(_equations(jaxpr.jaxpr))
    convs = [e for e in eqns if e.primitive.name == "conv_general_dilated"]
    dense = [e for e in convs if e.invars[0].aval.ndim > 3]  # 2D and 3D; 1D ones are Mamba's causal convs
    assert len(dense) == 1 + 6 + 2 * 9  # geometry stem and ResBlocks, U-Net double convs
    assert all(v.aval.dtype == jnp.bfloat16 for e in dense for v in e.invars)
    assert all(v.aval.dtype == jnp.float32 for e in convs if e not in dense for v in e.invars)
    scan_floats = [v.aval.dtype for e in eqns if e.primitive.name == "scan" for v in e.outvars
                   if jnp.issubdtype(v.aval.dtype, jnp.floating)]
    assert len(scan_floats) >= 6 and all(d == jnp.float32 for d in scan_floats)  # the six Mamba layers
    argmax = [e for e in eqns if e.primitive.name == "argmax"]
    assert argmax and all(e.invars[0].aval.dtype == jnp.float32 for e in argmax)


# ----------------------------------------------------------------------------------------------
# Building blocks
# ----------------------------------------------------------------------------------------------


def _upsample_reference(x, factor):
    """PyTorch's bilinear align_corners=True, one output pixel at a time."""
    b, h, w, c = x.shape
    out = np.zeros((b, h * factor, w * factor, c))
    for i in range(h * factor):
        for j in range(w * factor):
            sy, sx = i * (h - 1) / (h * factor - 1), j * (w - 1) / (w * factor - 1)
            y0, x0 = int(np.floor(sy)), int(np.floor(sx))
            y1, x1 = min(y0 + 1, h - 1), min(x0 + 1, w - 1)
            fy, fx = sy - y0, sx - x0
            out[:, i, j] = ((1 - fy) * (1 - fx) * x[:, y0, x0] + (1 - fy) * fx * x[:, y0, x1]
                            + fy * (1 - fx) * x[:, y1, x0] + fy * fx * x[:, y1, x1])
    return out


def test_upsample_align_corners_matches_reference():
    x = np.random.default_rng(0).normal(size=(2, 3, 5, 4)).astype(np.float32)
    up = np.asarray(occmamba.upsample_bilinear_align_corners(jnp.asarray(x)))
    np.testing.assert_allclose(up, _upsample_reference(x, 2), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(up[:, [0, -1]][:, :, [0, -1]], x[:, [0, -1]][:, :, [0, -1]], rtol=1e-6)


def test_class_major_reshape():
    nz, classes = 4, 3
    head = np.arange(2 * 3 * 5 * classes * nz, dtype=np.float32).reshape(2, 3, 5, classes * nz)
    logits = np.asarray(occmamba.class_major_logits(jnp.asarray(head), classes))
    assert logits.shape == (2, 3, 5, nz, classes)
    for cls in range(classes):
        for z in range(nz):
            np.testing.assert_array_equal(logits[..., z, cls], head[..., cls * nz + z])


@pytest.fixture(scope="module")
def voxelized():
    config = _tiny_config()
    batch = _batch(config)
    pv = jax.jit(occmamba.point_voxels, static_argnums=2)(batch["points"], batch["point_mask"], config)
    return batch, pv


def test_point_voxels_match_the_data_pipeline(voxelized):
    batch, pv = voxelized
    data_config = data.DataConfig(origin=ORIGIN, grid_shape=GRID)
    for scale in (0.5, 1, 2, 4, 8):
        for b in range(BATCH):
            keep = batch["point_mask"][b]
            expected = data.voxel_indices(batch["points"][b][keep], scale, data_config)
            np.testing.assert_array_equal(np.asarray(pv.indices[scale][b])[keep], expected)
            assert int(pv.voxels[scale].mask[b].sum()) == len(np.unique(expected, axis=0))


def test_vfe_centre_quirk(voxelized):
    batch, pv = voxelized
    xyz = jnp.asarray(batch["points"][..., :3])
    keep = batch["point_mask"]
    true_offsets = np.asarray(occmamba.point_offsets(xyz, pv.indices[0.5], pv.voxels[0.5], 0.1, ORIGIN))[keep]
    assert np.abs(true_offsets[:, 3:]).max() <= 0.05 + 1e-5  # within the 0.1 m voxel
    quirk = np.asarray(occmamba.point_offsets(xyz, pv.indices[0.5], pv.voxels[0.5], 0.2, ORIGIN))[keep]
    # 0.2 m spacing on 0.1 m indices: the "centre" lands near 2 xyz - origin, so the offset is about origin - xyz.
    np.testing.assert_allclose(quirk[:, 3:], np.asarray(ORIGIN) - np.asarray(xyz)[keep], atol=0.11)


def test_voxel_majority_label_matches_counter(voxelized):
    batch, pv = voxelized
    voxels = pv.voxels[8]
    majority = np.asarray(occmamba.voxel_majority_label(jnp.asarray(batch["point_labels"]), voxels))
    for b in range(BATCH):
        rows = np.asarray(voxels.point_row[b])
        for r in range(voxels.capacity):
            votes = Counter(batch["point_labels"][b][rows == r].tolist())
            if votes:
                top = max(votes.values())
                assert majority[b, r] == min(k for k, v in votes.items() if v == top)
            else:
                assert majority[b, r] == 255


# ----------------------------------------------------------------------------------------------
# Tiny preset: one jitted train step, determinism, inference
# ----------------------------------------------------------------------------------------------


def _compiled_train_step(config, graphdef, params, rest, batch):
    """The tiny network's loss and gradients as one compiled program: (loss, (out, batch stats)), grads."""

    def train_step(params, rest, batch, key):
        def loss(params):
            model = nnx.merge(graphdef, params, rest, copy=True)
            out = model(batch["points"], batch["point_mask"], batch["occupancy"], batch["point_labels"], aux=True,
                        dropout_key=key)
            total, _ = registry.occmamba_batch_loss(config, out, batch)
            return total, (out, nnx.state(model, nnx.BatchStat))

        return jax.value_and_grad(loss, has_aux=True)(params)

    return jax.jit(train_step).lower(params, rest, batch, jax.random.key(1)).compile()


@pytest.fixture(scope="module")
def tiny():
    config = _tiny_config()
    model = registry.init_model(registry.MODELS['occmamba'], config, seed=0)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    batch = _batch(config)
    train_step = _compiled_train_step(config, graphdef, params, rest, batch)
    result = train_step(params, rest, batch, jax.random.key(1))
    return dict(config=config, model=model, params=params, rest=rest, batch=batch, step=train_step, result=result)


def test_tiny_train_step(tiny):
    config = tiny["config"]
    (loss, (out, batch_stats)), grads = tiny["result"]
    assert out.logits.shape == (BATCH, *GRID, 20) and out.logits.dtype == jnp.float32
    for (logits, target), scale in zip(out.semantic, (2, 4, 8)):
        cap = min(POINTS, int(np.prod(config.scale_grid(scale))))
        assert logits.shape == (BATCH, cap, 19) and target.shape == (BATCH, cap)
        assert set(np.unique(target)) <= set(range(19)) | {255}
    assert [c.shape for c in out.completion] == [(BATCH, *(n // s for n in GRID), 2) for s in (2, 4, 8)]
    assert np.isfinite(loss) and loss > 0
    flat = [(path, np.asarray(v[...])) for path, v in nnx.to_flat_state(grads)]
    assert all(np.isfinite(g).all() for _, g in flat)
    # Every parameter takes part, except SGFE's scale_selection, which the reference builds but never calls.
    silent = sorted(path for path, g in flat if not g.any())
    assert silent and all("scale_selection" in path for path in silent)
    old = nnx.state(tiny["rest"], nnx.BatchStat)
    moved = [not np.allclose(a, b) for a, b in zip(jax.tree.leaves(old), jax.tree.leaves(batch_stats))]
    assert all(moved)


def _smooth_gradients(graphdef, params, rest, batch):
    """Gradients of a smooth function of every output (logits, semantic and completion heads). The network's own
    loss would not do for comparing two programs: the Lovasz term sorts the errors, so a rounding difference in
    the forward pass can reorder near-ties and move its gradient by far more than the rounding."""

    def loss(params):
        model = nnx.merge(graphdef, params, rest, copy=True)
        out = model(batch["points"], batch["point_mask"], batch["occupancy"], batch["point_labels"], aux=True,
                    dropout_key=jax.random.key(1))
        outputs = [out.logits, *(logits for logits, _ in out.semantic), *out.completion]
        return sum(jnp.sum(jnp.sin(3.0 * x) + 0.5 * x**2) for x in outputs)

    return jax.jit(jax.grad(loss))(params)


def test_remat_gives_the_same_step_in_less_memory(tiny):
    config = _tiny_config(remat=True)
    graphdef, params, rest = nnx.split(registry.init_model(registry.MODELS['occmamba'], config, seed=0), nnx.Param, ...)
    step = _compiled_train_step(config, graphdef, params, rest, tiny["batch"])
    (loss, (out, stats)), _ = step(params, rest, tiny["batch"], jax.random.key(1))
    (loss0, (out0, stats0)), _ = tiny["result"]
    np.testing.assert_allclose(loss, loss0, rtol=1e-6)
    # XLA fuses the recomputed stages otherwise, so sums run in another order: 1.4e-5 at most on this grid.
    np.testing.assert_allclose(out.logits, out0.logits, rtol=1e-5, atol=3e-5)
    grads = _smooth_gradients(graphdef, params, rest, tiny["batch"])
    grads0 = _smooth_gradients(nnx.split(tiny["model"], nnx.Param, ...)[0], tiny["params"], tiny["rest"], tiny["batch"])
    for new, old in ((grads, grads0), (stats, stats0)):
        # One tolerance per tree: some gradients are rounding noise (a conv bias before a batch norm has none).
        a, b = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(t)]) for t in (new, old))
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * np.abs(b).max())
    saved = step.memory_analysis().temp_size_in_bytes
    assert saved < 0.8 * tiny["step"].memory_analysis().temp_size_in_bytes  # 28 % less on this small grid


def test_tiny_determinism(tiny):
    again = nnx.state(registry.init_model(registry.MODELS['occmamba'], tiny["config"], seed=0), nnx.Param)
    other = nnx.state(registry.init_model(registry.MODELS['occmamba'], tiny["config"], seed=1), nnx.Param)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(tiny["params"]), jax.tree.leaves(again)))
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(tiny["params"]), jax.tree.leaves(other)))
    (loss, _), grads = tiny["step"](tiny["params"], tiny["rest"], tiny["batch"], jax.random.key(1))
    (loss0, _), grads0 = tiny["result"]
    assert loss == loss0
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(grads0)))


def test_tiny_predict(tiny):
    predict = occmamba.make_predict(tiny["config"])
    state = nnx.state(tiny["model"])
    ids = predict(state, tiny["batch"])
    assert ids.shape == (BATCH, *GRID) and ids.dtype == jnp.uint8
    assert int(ids.max()) < 20
    np.testing.assert_array_equal(predict(state, tiny["batch"]), ids)  # eval mode: no dropout
    np.testing.assert_array_equal(predict(nnx.to_pure_dict(state), tiny["batch"]), ids)
    # Inference uses the running statistics, so moving them changes the prediction.
    shifted = jax.tree.map(lambda v: v + 5.0, nnx.state(tiny["model"], nnx.BatchStat))
    assert not np.array_equal(predict(nnx.merge_state(state, shifted), tiny["batch"]), ids)
