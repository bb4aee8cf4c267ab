"""EGO-Swarm's topological alternatives (anchor_pairs.flip_segments) at three segments, 8 candidates, against a
direct numpy statement of the rule."""

import jax.numpy as jnp
import numpy as np

from omega_jax.planning.anchor_pairs import PairSet, flip_segments
from omega_jax.planning.inflated_map import make_map


def test_eight_candidates_flip_exactly_their_segments():
    rng = np.random.default_rng(0)
    n, slots = 10, 2
    q = rng.uniform(1.0, 3.0, (n, 3)).astype(np.float32)
    v = rng.normal(size=(n, slots, 3))
    v = (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)
    p = (q[:, None] + 0.3 * v).astype(np.float32)
    labels = np.array([0, 1, 1, 2, 2, 2, 0, 1, 0, 0])  # segment 3 has no point: it cannot flip
    p[4, 0] = q[4]  # a pair on its control point: the flipped point stays within a voxel, segment 2 is unusable
    pairs = PairSet(p=jnp.asarray(p), v=jnp.asarray(v), valid=jnp.ones((n, slots), bool), count=jnp.full(n, slots))
    free = make_map(np.zeros((48, 48, 48), bool), jnp.zeros(3), 0.1, 0.0, 1)
    out, valid = flip_segments(pairs, free, jnp.asarray(q), jnp.asarray(labels), max_segments=3, march_steps=4)
    assert out.p.shape == (8, n, slots, 3) and valid.shape == (8,)
    usable = {1: True, 2: False, 3: False}
    for c in range(8):
        flipped = {s for s in (1, 2, 3) if (c >> (s - 1)) & 1}
        assert bool(valid[c]) == all(usable[s] for s in flipped), c
        want_p, want_v = p.copy(), v.copy()
        for i in range(n):
            if labels[i] in flipped:  # the first slot only: v' = -v, p' = Q - v |p - Q| (free at once here)
                want_v[i, 0] = -v[i, 0]
                want_p[i, 0] = q[i] - v[i, 0] * np.linalg.norm(p[i, 0] - q[i])
        np.testing.assert_allclose(np.asarray(out.p[c]), want_p, atol=1e-4, err_msg=str(c))  # a sqrt(eps) in |p - Q|
        np.testing.assert_array_equal(np.asarray(out.v[c]), want_v, err_msg=str(c))
