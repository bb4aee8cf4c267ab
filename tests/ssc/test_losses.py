"""OccMamba losses against straightforward numpy references; gradients; the total objective."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.ssc import losses


def np_softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def reference_weighted_ce(logits, target, weights, ignore=255):
    """torch.nn.functional.cross_entropy(weight=w, ignore_index=255, reduction='mean'), written out."""
    logits, target = logits.reshape(-1, logits.shape[-1]).astype(np.float64), target.reshape(-1)
    keep = target != ignore
    logp = np.log(np_softmax(logits[keep]))
    w = weights[target[keep]]
    return -(w * logp[np.arange(keep.sum()), target[keep]]).sum() / w.sum()


def reference_lovasz(probs, target, ignore=255):
    """Berman et al.'s lovasz_softmax_flat(classes='present') after dropping ignored voxels."""
    probs, target = probs.reshape(-1, probs.shape[-1]).astype(np.float64), target.reshape(-1)
    keep = target != ignore
    probs, target = probs[keep], target[keep]
    values = []
    for c in range(probs.shape[1]):
        fg = (target == c).astype(np.float64)
        if fg.sum() == 0:
            continue
        errors = np.abs(fg - probs[:, c])
        order = np.argsort(-errors, kind="stable")
        errors, fg_sorted = errors[order], fg[order]
        gts = fg_sorted.sum()
        jaccard = 1.0 - (gts - np.cumsum(fg_sorted)) / (gts + np.cumsum(1 - fg_sorted))
        jaccard[1:] = jaccard[1:] - jaccard[:-1]
        values.append(errors @ jaccard)
    return np.mean(values) if values else 0.0


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(2, 8, 8, 4, 20)).astype(np.float32) * 2
    target = rng.integers(0, 20, size=(2, 8, 8, 4))
    target[:, :, :, 0] = 0
    target[rng.random(target.shape) < 0.2] = 255
    target[target == 7] = 3  # class 7 absent: must not enter the Lovasz mean
    return logits, target


def test_class_weights_match_design_values():
    sc = [0.04395, 0.06033, 0.0852, 0.08558, 0.07474, 0.07342, 0.08013, 0.07965, 0.08177, 0.05575, 0.06527,
          0.05676, 0.06833, 0.056, 0.06035, 0.05296, 0.06878, 0.05739, 0.07165, 0.07862]  # fmt: skip
    ss = [0.05608, 0.07887, 0.07574, 0.06774, 0.06666, 0.07563, 0.08249, 0.08869, 0.05181, 0.06, 0.05276, 0.06383,
          0.05193, 0.05425, 0.05005, 0.06211, 0.05353, 0.06527, 0.07158]  # fmt: skip
    np.testing.assert_allclose(losses.class_weights(losses.SC_CLASS_FREQ), sc, atol=6e-6)
    np.testing.assert_allclose(losses.class_weights(losses.SS_CLASS_FREQ), ss, atol=6e-6)


def test_weighted_ce_matches_pytorch_normalisation(batch):
    logits, target = batch
    weights = np.random.default_rng(1).uniform(0.1, 2.0, 20).astype(np.float32)
    ours = float(losses.weighted_cross_entropy(jnp.asarray(logits), jnp.asarray(target), jnp.asarray(weights)))
    assert ours == pytest.approx(reference_weighted_ce(logits, target, weights), rel=1e-5)
    # Normalising by the summed weights is not the same as by the count of voxels.
    keep = target != 255
    by_count = reference_weighted_ce(logits, target, weights) * weights[target[keep]].sum() / keep.sum()
    assert abs(ours - by_count) > 1e-3
    unweighted = float(losses.weighted_cross_entropy(jnp.asarray(logits), jnp.asarray(target)))
    assert unweighted == pytest.approx(reference_weighted_ce(logits, target, np.ones(20)), rel=1e-5)


def test_lovasz_matches_numpy_on_random_inputs(batch):
    logits, target = batch
    probs = np_softmax(logits)
    ours = float(losses.lovasz_softmax(jnp.asarray(probs), jnp.asarray(target)))
    assert ours == pytest.approx(reference_lovasz(probs, target), rel=1e-5)
    for seed in range(3):  # few classes present, many ignored
        rng = np.random.default_rng(10 + seed)
        t = rng.choice([0, 2, 255], size=(300,))
        p = np_softmax(rng.normal(size=(300, 5)))
        assert float(losses.lovasz_softmax(jnp.asarray(p), jnp.asarray(t))) == pytest.approx(reference_lovasz(p, t), rel=1e-5)


def test_lovasz_properties():
    target = np.array([0, 1, 2, 2, 255, 1])
    onehot = np.eye(3)[np.where(target == 255, 0, target)]
    assert float(losses.lovasz_softmax(jnp.asarray(onehot), jnp.asarray(target))) == pytest.approx(0.0, abs=1e-7)
    # Ignored entries change nothing, whatever their probabilities.
    p = np_softmax(np.random.default_rng(3).normal(size=(6, 3)))
    padded_t = np.concatenate([target, np.full(50, 255)])
    padded_p = np.concatenate([p, np_softmax(np.random.default_rng(4).normal(size=(50, 3)))])
    a = float(losses.lovasz_softmax(jnp.asarray(p), jnp.asarray(target)))
    b = float(losses.lovasz_softmax(jnp.asarray(padded_p), jnp.asarray(padded_t)))
    assert a == pytest.approx(b, rel=1e-6)
    all_ignored = jnp.full((4,), 255)
    assert float(losses.lovasz_softmax(jnp.asarray(p[:4]), all_ignored)) == 0.0
    assert float(losses.weighted_cross_entropy(jnp.zeros((4, 3)), all_ignored)) == 0.0


def test_lovasz_backward_works_one_class_at_a_time():
    # Batched over the classes, value and gradient took 12 (C, N) float arrays of temporaries (the sorted keys,
    # curves and ranks of every class at once); class by class, with only the keys kept, 3.25 (2026-12-21).
    n, c = 2**14, 20
    rng = np.random.default_rng(7)
    probs = jax.nn.softmax(jnp.asarray(rng.normal(size=(n, c)), jnp.float32))
    target = jnp.asarray(rng.integers(0, c, n))
    compiled = jax.jit(jax.value_and_grad(losses.lovasz_softmax)).lower(probs, target).compile()
    assert compiled.memory_analysis().temp_size_in_bytes < 6 * n * c * 4


def test_targets():
    label = jnp.array([0, 1, 19, 255, 9])
    np.testing.assert_array_equal(losses.completion_target(label), [0, 1, 1, 255, 1])
    np.testing.assert_array_equal(losses.semantic_target(label), [255, 0, 18, 255, 8])


def test_total_objective_and_gradients(batch):
    logits, target = batch
    rng = np.random.default_rng(5)
    sem = [(jnp.asarray(rng.normal(size=(64, 19)), jnp.float32), jnp.asarray(rng.choice([0, 4, 18, 255], 64)))
           for _ in range(3)]  # fmt: skip
    comp = []
    for factor in (2, 4, 8):
        t = losses.completion_target(jnp.asarray(target[:, ::factor, ::factor, ::2]))
        comp.append((jnp.asarray(rng.normal(size=t.shape + (2,)), jnp.float32), t))

    def objective(main, sem_logits, comp_logits):
        return losses.occmamba_loss(main, jnp.asarray(target), [(lg, t) for lg, (_, t) in zip(sem_logits, sem)],
                                    [(lg, t) for lg, (_, t) in zip(comp_logits, comp)])  # fmt: skip

    inputs = (jnp.asarray(logits), [lg for lg, _ in sem], [lg for lg, _ in comp])
    total, terms = jax.jit(objective)(*inputs)
    sc = losses.class_weights(losses.SC_CLASS_FREQ)
    ss = losses.class_weights(losses.SS_CLASS_FREQ)
    main = reference_weighted_ce(logits, target, sc) + reference_lovasz(np_softmax(logits), target)
    assert float(terms["main"]) == pytest.approx(main, rel=1e-5)
    expected = 3 * main
    for k, (lg, tg) in enumerate(sem):
        lg, tg = np.asarray(lg), np.asarray(tg)
        ref = reference_weighted_ce(lg, tg, ss) + reference_lovasz(np_softmax(lg), tg)
        assert float(terms[f"semantic_{k}"]) == pytest.approx(ref, rel=1e-5)
        expected += ref
    for k, (lg, tg) in enumerate(comp):
        lg, tg = np.asarray(lg), np.asarray(tg)
        ref = reference_weighted_ce(lg, tg, np.ones(2)) + reference_lovasz(np_softmax(lg), tg)
        assert float(terms[f"completion_{k}"]) == pytest.approx(ref, rel=1e-5)
        expected += ref
    assert float(total) == pytest.approx(expected, rel=1e-5)
    assert sorted(terms) == ["completion_0", "completion_1", "completion_2", "main", "semantic_0", "semantic_1", "semantic_2"]

    grads = jax.jit(jax.grad(lambda *a: objective(*a)[0], argnums=(0, 1, 2)))(*inputs)
    leaves = jax.tree.leaves(grads)
    assert all(bool(jnp.isfinite(g).all()) for g in leaves)
    main_grad = np.asarray(grads[0])
    assert np.abs(main_grad[target == 255]).max() == 0.0  # ignored voxels get no gradient
    assert np.abs(main_grad[target != 255]).max() > 0.0


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(6)
    logits = rng.normal(size=(40, 4))
    target = rng.choice([0, 1, 3, 255], 40)
    with jax.enable_x64(True):
        x, t = jnp.asarray(logits, jnp.float64), jnp.asarray(target)
        f = lambda z: losses.ce_lovasz(z, t, jnp.asarray([0.5, 1.0, 2.0, 1.5]))  # noqa: E731
        g = np.asarray(jax.grad(f)(x))
        direction = rng.normal(size=logits.shape)
        eps = 1e-6
        fd = (float(f(x + eps * direction)) - float(f(x - eps * direction))) / (2 * eps)
    assert float((g * direction).sum()) == pytest.approx(fd, rel=1e-4)


def test_lovasz_row_gradient_with_ties_is_the_block_mean():
    """Elements with equal errors and labels share one gradient, the mean of the Jaccard curve's steps over their
    block of the sorted order: against the same block found by binary search (numpy) on inputs with many ties."""
    rng = np.random.default_rng(11)
    n = 3000
    errors = jnp.asarray(rng.integers(0, 9, n) / 8.0, jnp.float32)  # 9 levels: blocks of hundreds
    fg = jnp.asarray(rng.integers(0, 2, n), jnp.float32)
    _, vjp = jax.vjp(losses._lovasz_row, errors, fg)
    got = np.asarray(vjp(jnp.asarray(1.0, jnp.float32))[0])
    keys = np.asarray(losses._packed_keys(errors, fg))
    sorted_keys = np.sort(keys)
    _, _, jaccard = losses._sorted_curve(jnp.asarray(keys), jnp.float32)
    padded = np.concatenate([[0.0], np.asarray(jaccard, np.float64)])
    lo, hi = np.searchsorted(sorted_keys, keys, "left"), np.searchsorted(sorted_keys, keys, "right")
    want = (padded[hi] - padded[lo]) / (hi - lo)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    assert len(np.unique(keys)) < 20 and np.abs(got).max() > 0
