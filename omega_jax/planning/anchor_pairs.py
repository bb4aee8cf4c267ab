"""EGO-Planner's {p, v} anchor pairs, vectorised: segmentation, construction, rebound test, flips.

A pair (p_ij, v_ij) of control point Q_i says "the obstacle surface is at p, free space lies along v":
the clearance D_ij = (Q_i - p_ij) . v_ij is negative inside the obstacle and the collision cost drives
it above the safety distance. Each point keeps up to K pairs in a ring buffer. Pairs come from a
collision-free guide polyline (the kinodynamic A* path): the plane through Q_j with normal
Q_{j+1} - Q_{j-1} cuts the guide at I (crossing nearest to Q_j); marching from I toward Q_j, the last
free sample before the obstacle is p and v = normalize(I - Q_j).

AGR rule (our own formulation, docs/deviations.md): a ground control point keeps z frozen, so its v is projected
onto the xy-plane; when its guide crossing I is airborne the point switches to air mode instead.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from omega_jax.planning.inflated_map import OccupancyMap, height_above_floor, is_occupied

__all__ = [
    "PairSet",
    "add_pairs",
    "clearances",
    "empty_pairs",
    "flip_segments",
    "known_collision",
    "polygon_collision_points",
    "segment_labels",
]

_EPS = 1e-9


@flax.struct.dataclass
class PairSet:
    """Anchor pairs: p (N, K, 3) m, v (N, K, 3) unit, valid (N, K) bool, count (N,) pairs written."""

    p: jax.Array
    v: jax.Array
    valid: jax.Array
    count: jax.Array


def empty_pairs(num_points: int, slots: int) -> PairSet:
    """A PairSet with no pairs for ``num_points`` control points and ``slots`` pairs each."""
    z = jnp.zeros((num_points, slots, 3), jnp.float32)
    return PairSet(p=z, v=z, valid=jnp.zeros((num_points, slots), bool), count=jnp.zeros(num_points, jnp.int32))


def _normalize(x: jax.Array) -> jax.Array:
    return x / jnp.sqrt(jnp.sum(x * x, -1, keepdims=True) + _EPS)


def clearances(pairs: PairSet, q: jax.Array) -> jax.Array:
    """D_ij = (Q_i - p_ij) . v_ij, (N, K) m (meaningful where ``pairs.valid``)."""
    return jnp.sum((q[:, None, :] - pairs.p) * pairs.v, -1)


def known_collision(pairs: PairSet, q: jax.Array, resolution: jax.Array) -> jax.Array:
    """(N,) bool: some pair already says the point is behind an obstacle surface (D < resolution)."""
    return jnp.any(pairs.valid & (clearances(pairs, q) < resolution), axis=-1)


def polygon_collision_points(m: OccupancyMap, q: jax.Array, rows: jax.Array, edge_samples: int) -> jax.Array:
    """(N,) bool: control points (within ``rows``) touching an occupied edge of the control polygon."""
    s = jnp.linspace(0.0, 1.0, edge_samples)
    pts = q[:-1, None, :] + s[None, :, None] * (q[1:] - q[:-1])[:, None, :]
    edge_hit = jnp.any(is_occupied(m, pts), axis=-1)  # edge (Q_i, Q_i+1), (N-1,)
    hit = jnp.zeros(q.shape[0], bool).at[:-1].set(edge_hit) | jnp.zeros(q.shape[0], bool).at[1:].set(edge_hit)
    return hit & rows


def segment_labels(flags: jax.Array) -> jax.Array:
    """(N,) int32: 1-based run index of each true entry of ``flags``, 0 elsewhere."""
    starts = flags & ~jnp.concatenate([jnp.zeros(1, bool), flags[:-1]])
    return jnp.where(flags, jnp.cumsum(starts), 0).astype(jnp.int32)


def _guide_crossings(q: jax.Array, guide: jax.Array):
    """Crossing I (N, 3) of each point's normal plane with the guide nearest to it, and found (N,)."""
    tangent = jnp.zeros_like(q).at[1:-1].set(q[2:] - q[:-2])
    s = jnp.einsum("nld,nd->nl", guide[None, :, :] - q[:, None, :], tangent)
    s0, s1 = s[:, :-1], s[:, 1:]
    cross = (s0 * s1 <= 0) & ~((s0 == 0) & (s1 == 0))
    denom = jnp.where(cross, s0 - s1, 1.0)
    frac = jnp.clip(jnp.where(cross, s0 / denom, 0.0), 0.0, 1.0)
    pts = guide[None, :-1, :] + frac[..., None] * (guide[None, 1:, :] - guide[None, :-1, :])
    dist = jnp.where(cross, jnp.sum((pts - q[:, None, :]) ** 2, -1), jnp.inf)
    best = jnp.argmin(dist, axis=1)
    found = jnp.any(cross, axis=1) & jnp.any(tangent != 0, axis=-1)
    return jnp.take_along_axis(pts, best[:, None, None], axis=1)[:, 0], found


def _march_to_surface(m: OccupancyMap, start: jax.Array, target: jax.Array, steps: int) -> jax.Array:
    """Last free sample (N, 3) marching from ``start`` toward ``target`` in map-resolution steps."""
    d = target - start
    length = jnp.sqrt(jnp.sum(d * d, -1, keepdims=True) + _EPS)
    travel = jnp.minimum(jnp.arange(1, steps + 1)[None, :, None] * m.resolution, length[:, None, :])
    samples = start[:, None, :] + travel * (d / length)[:, None, :]
    hit = is_occupied(m, samples)
    first = jnp.argmax(hit, axis=1)
    back = jnp.where((first > 0)[:, None], jnp.take_along_axis(samples, jnp.maximum(first - 1, 0)[:, None, None], 1)[:, 0], start)
    return jnp.where(jnp.any(hit, axis=1)[:, None], back, target)


def _fill_within_runs(flags: jax.Array, have: jax.Array):
    """Index (N,) of the pair each flagged point uses: its own, else the nearest earlier, else later one
    in the same run (EGO's forward-then-backward fill); and whether one exists."""
    labels = segment_labels(flags)
    idx = jnp.arange(flags.shape[0])
    own = flags & have
    fwd = jax.lax.cummax(jnp.where(own, idx, -1))
    bwd = jnp.flip(-jax.lax.cummax(jnp.flip(jnp.where(own, -idx, -flags.shape[0] * 2))))
    fwd_ok = (fwd >= 0) & (labels[jnp.clip(fwd, 0)] == labels)
    bwd_ok = (bwd < flags.shape[0]) & (labels[jnp.clip(bwd, 0, flags.shape[0] - 1)] == labels)
    src = jnp.where(own, idx, jnp.where(fwd_ok, fwd, jnp.clip(bwd, 0, flags.shape[0] - 1)))
    return src, flags & (own | fwd_ok | bwd_ok)


def add_pairs(
    pairs: PairSet, m: OccupancyMap, q: jax.Array, needs: jax.Array, ground: jax.Array, guide: jax.Array, ground_judge: float, march_steps: int, air_margin: int
):
    """Write new pairs for the control points flagged in ``needs`` (N,); returns (PairSet, ground (N,)).

    q (N, 3) m, ground (N,) bool (frozen-z points), guide (L, 3) m collision-free polyline. Points
    switched to air also release ``air_margin`` ground neighbours on each side, so the curve has room
    to take off and land (TABV's flying runs likewise take in the neighbouring ground samples).
    """
    crossing, found = _guide_crossings(q, guide)
    p = _march_to_surface(m, crossing, q, march_steps)
    to_air = needs & found & (height_above_floor(m, crossing) > ground_judge)
    window = jnp.ones(2 * air_margin + 1)
    released = jnp.convolve(to_air.astype(jnp.float32), window, mode="same") > 0
    ground = ground & ~released
    v = crossing - q
    v = _normalize(jnp.where(ground[:, None], v * jnp.array([1.0, 1.0, 0.0]), v))
    src, ok = _fill_within_runs(needs, found)
    p, v = p[src], v[src]
    slot = pairs.count % pairs.valid.shape[1]
    write = jax.nn.one_hot(slot, pairs.valid.shape[1], dtype=bool) & ok[:, None]
    new = pairs.replace(
        p=jnp.where(write[..., None], p[:, None, :], pairs.p),
        v=jnp.where(write[..., None], v[:, None, :], pairs.v),
        valid=pairs.valid | write,
        count=pairs.count + ok,
    )
    return new, ground


def flip_segments(pairs: PairSet, m: OccupancyMap, q: jax.Array, labels: jax.Array, max_segments: int, march_steps: int):
    """EGO-Swarm's topological alternatives: (2^S pair sets stacked on axis 0, valid (2^S,)).

    For segment s (label s + 1, first pair slot only), v' = -v and p' = Q - v |p - Q|, marched along v'
    to the first free cell (at most ``march_steps`` voxels); a segment is unusable when no free cell is found
    or p' stays within one voxel of Q. Candidate c flips the segments whose bit is set in c.
    """
    dist = jnp.sqrt(jnp.sum((pairs.p[:, 0] - q) ** 2, -1) + _EPS)
    v_flip = -pairs.v[:, 0]
    p0 = q + v_flip * dist[:, None]
    travel = jnp.arange(march_steps + 1) * m.resolution
    samples = p0[:, None, :] + travel[None, :, None] * v_flip[:, None, :]
    free = ~is_occupied(m, samples)
    first = jnp.argmax(free, axis=1)
    p_flip = jnp.take_along_axis(samples, first[:, None, None], 1)[:, 0]
    point_ok = jnp.any(free, axis=1) & (jnp.sqrt(jnp.sum((p_flip - q) ** 2, -1)) >= m.resolution)
    seg_ids = jnp.arange(1, max_segments + 1)
    in_seg = labels[None, :] == seg_ids[:, None]  # (S, N)
    seg_ok = jnp.any(in_seg, axis=1) & jnp.all(~in_seg | point_ok[None, :], axis=1)
    combos = (jnp.arange(2**max_segments)[:, None] >> jnp.arange(max_segments)[None, :]) & 1  # (C, S)
    flip_point = jnp.any(combos[:, :, None].astype(bool) & in_seg[None], axis=1)  # (C, N)
    combo_ok = jnp.all(~combos.astype(bool) | seg_ok[None, :], axis=1)

    def variant(flip):
        first_slot = flip[:, None] & (jnp.arange(pairs.valid.shape[1]) == 0)[None, :]
        return pairs.replace(
            p=jnp.where(first_slot[..., None], p_flip[:, None, :], pairs.p),
            v=jnp.where(first_slot[..., None], v_flip[:, None, :], pairs.v),
        )

    return jax.vmap(variant)(flip_point), combo_ok
