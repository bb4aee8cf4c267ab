"""Multi-object tracker of moving obstacles built only from sensor returns (no simulator state).

One scan goes through four fixed-shape stages, each a pure function that jits and vmaps:

1. :func:`candidates`: the returns that may lie on a mover: hits inside a height band that the static world does
   not explain. Which returns are explained is the caller's (R,) bool; :func:`explained_by_map` computes it from
   the robot's :class:`~omega_jax.mapping.local_map.LocalMap` (rule below).
2. :func:`detect`: candidates are binned into a 2-D grid of cells around the sensor, the occupied cells are
   labelled by 8-connected components (min-label propagation with pointer jumping until nothing changes, at most
   ``label_iters`` rounds), and the components of at least ``min_points`` returns and an RMS radius between
   ``min_spread`` and ``max_spread`` become at most D :class:`Detections` (the D with most returns). Each detection's centroid is moved away
   from the sensor by the bias of a cylinder of ``object_radius`` seen from there (:func:`centroid_bias`).
3. :func:`update`: every track's constant-velocity Kalman filter is predicted to time t, detections are assigned
   to tracks greedily by Euclidean distance (closest pair first, one detection per track, pairs farther than
   ``gate`` never), assigned tracks get the Kalman update, unassigned detections farther than ``merge_distance``
   from every track (and from every larger detection) start tentative tracks in free slots, a tentative track is
   confirmed at ``confirm_hits`` hits, and tracks die after ``tentative_coast`` (tentative) or ``max_coast``
   (confirmed) s without a detection; of two tracks closer than ``merge_distance`` the weaker one dies.
4. :func:`predicted`: the moving confirmed tracks extrapolated to any time, for the planner
   (``Movers(*predicted(cfg, state, t))`` in the closed loop's terms).

The map rule (:func:`explained_by_map` with ``slack`` and ``explain_logodds``): a return is a candidate only if
its voxel has been observed and neither it nor any voxel within ``slack`` voxels of it holds log-odds above
``explain_logodds`` (occupied belief). Returns in occupied voxels (static surfaces), in never-observed voxels and
outside the map are explained. Returns that a live track claims (:func:`on_tracks`, the tracks predicted to the
scan's time) are explained only by voxels above ``claim_logodds`` (repeatedly hit: static surfaces), never by
never-observed ones, so a tracked mover stays visible next to the weak marks it left before it was tracked. The
map must not learn the movers being tracked, or their next returns land on their own marks: integrate each scan
with ``mark=~on_tracks(...)`` (:func:`track_scan` does all of it in the right order). Confirmed tracks slower than
``min_speed`` are static: they claim no returns (so the map learns what they stand on) and are not reported.

Static surfaces (the reporting rule): a detection's ``surface`` share is the share of its returns within
``surface_slack`` voxels of a voxel with log-odds above ``explain_logodds``, and a track's running share (its
first detection's share, then an exponential average with gain ``surface_gain`` per detection) above
``max_surface_share`` keeps it from being reported. Clusters on a static surface lie next to its occupied voxels
(returns in voxels that rays have grazed free, on walls and thin ring tubes, pass the map rule without slack);
returns of a mover in space observed free do not, since the map does not learn the movers being tracked.

Failure modes of these rules: a mover first seen in never-observed space (at start-up, emerging from behind an
obstacle, entering the map's edge) is marked into the map like a wall and is detected once part of it moves into
space observed free (its leading edge when it moves across the view, at once when it approaches); a mover that
only recedes from the sensor moves into its own shadow, never observed, and is detected late; a mover that stops
becomes a static track and then part of the map. With no slack, returns of a static surface in voxels that rays
have grazed free make spurious detections and tracks, which can slide along the surface as the sensor moves; the
surface share keeps most of them unreported (``min_speed`` alone does not: a young track's velocity estimate
exceeds it). A mover within a voxel of occupied ones (a static surface, the marks it left before it was tracked,
those of untracked movers) has a high surface share too and is reported late.

Centroid bias: the returns of a cylinder lie on its near side. For rays evenly spread in bearing (LiDAR azimuths,
camera columns) their mean lies ``centroid_bias(r, d)`` nearer the sensor than the axis: pi r / 4 for a distant
sensor, not the 2 r / pi of points evenly spread along the visible half circle. A partly occluded or partly
visible (field-of-view edge) mover gets a laterally biased detection that the filter only smooths.

Frames and units: world frame, metres, seconds. Several sensors are fused by calling :func:`update` once per scan
in time order (equal times are allowed: the prediction step is then the identity).
"""

from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.mapping import local_map

__all__ = [
    "Detections",
    "TrackState",
    "TrackerConfig",
    "candidates",
    "centroid_bias",
    "cv_predict",
    "cv_update",
    "detect",
    "explained_by_map",
    "init_tracks",
    "label_components",
    "on_tracks",
    "predicted",
    "track_scan",
    "update",
]


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Static tracker settings (hashable). Defaults suit 0.3 m movers at 0.2 to 1 m/s scanned at 10 Hz in a local
    map of 0.1 m voxels."""

    max_tracks: int = 16  # K: track slots (count)
    max_detections: int = 16  # D: detections kept per scan, those with most returns (count)
    cell: float = 0.25  # clustering cell size (m); returns in 8-adjacent cells join one cluster
    grid_cells: int = 64  # clustering grid side (cells), centred on the sensor; candidates outside are dropped
    label_iters: int = 32  # most rounds of connected-component label propagation (count)
    min_points: int = 3  # fewest returns of a detection (count)
    max_spread: float = 0.5  # largest RMS distance of a detection's returns from their centroid (m)
    min_spread: float = 0.03  # smallest such distance (m): one beam column on a grazed wall is no object
    z_band: tuple[float, float] = (0.15, 3.0)  # world heights of the returns considered, lowest and highest (m)
    gate: float = 1.0  # largest distance between a track's prediction and a detection assigned to it (m)
    accel_noise: float = 1.0  # process noise: std of the piecewise-constant white acceleration (m/s^2)
    meas_noise: float = 0.05  # measurement noise: std of a detection's position per axis (m)
    init_vel_std: float = 1.0  # velocity std of a newborn track, whose velocity starts at 0 (m/s)
    confirm_hits: int = 3  # detections that confirm a tentative track (count)
    tentative_coast: float = 0.25  # time without detection that deletes a tentative track (s)
    max_coast: float = 1.0  # time without detection that deletes a confirmed track (s)
    object_radius: float = 0.3  # radius of the tracked cylinders, for the centroid bias (m; 0: no correction)
    merge_distance: float = 0.4  # no birth this close to a track; of two tracks this close the weaker dies (m)
    claim_margin: float = 0.2  # on_tracks claims returns within object_radius + this of a live track (m)
    claimed_candidates: bool = False  # returns on_tracks claims before the update are explained only by claim_logodds
    claim_logodds: float = 2.0  # log-odds above which a voxel explains claimed returns in and next to it
    min_speed: float = 0.0  # confirmed tracks slower than this (m/s) are static: not reported, claim no returns
    surface_slack: int = 1  # voxels around a return (per axis and side) within which a voxel above explain_logodds
    # puts the return on a static surface (count)
    surface_gain: float = 0.3  # weight of each detection in a track's running on-surface share (fraction in (0, 1])
    max_surface_share: float = 1.0  # tracks whose running on-surface share exceeds this are not reported (fraction)
    explain_logodds: float = 0.0  # map log-odds above which a voxel explains the other returns in and next to it
    slack: int = 1  # voxels around a return's own voxel whose belief may explain it (count per axis and side)

    def __post_init__(self):
        def need(name, ok, what):
            if not ok:
                raise ValueError(f"TrackerConfig.{name} must be {what}, got {getattr(self, name)!r}")

        for name, low in (("max_tracks", 1), ("max_detections", 1), ("grid_cells", 3), ("label_iters", 1),
                          ("min_points", 1), ("confirm_hits", 1)):
            v = getattr(self, name)
            need(name, isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= low,
                 f"an integer >= {low}")
        for name in ("cell", "max_spread", "gate", "accel_noise", "meas_noise", "init_vel_std", "tentative_coast",
                     "max_coast"):
            v = getattr(self, name)
            need(name, isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0,
                 "a finite number > 0")
        need("claimed_candidates", isinstance(self.claimed_candidates, bool), "a bool")
        need("slack", isinstance(self.slack, (int, np.integer)) and not isinstance(self.slack, bool) and self.slack >= 0,
             "an integer >= 0")
        for name in ("object_radius", "merge_distance", "claim_margin", "min_spread", "min_speed", "claim_logodds"):
            v = getattr(self, name)
            need(name, isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0,
                 "a finite number >= 0")
        need("explain_logodds", isinstance(self.explain_logodds, (int, float)) and not isinstance(self.explain_logodds, bool)
             and math.isfinite(self.explain_logodds), "a finite number")
        need("surface_slack", isinstance(self.surface_slack, (int, np.integer)) and not isinstance(self.surface_slack, bool)
             and self.surface_slack >= 0, "an integer >= 0")
        need("surface_gain", isinstance(self.surface_gain, (int, float)) and not isinstance(self.surface_gain, bool)
             and 0 < self.surface_gain <= 1, "a number in (0, 1]")
        need("max_surface_share", isinstance(self.max_surface_share, (int, float))
             and not isinstance(self.max_surface_share, bool) and 0 <= self.max_surface_share <= 1, "a number in [0, 1]")
        zb = self.z_band
        need("z_band", isinstance(zb, tuple) and len(zb) == 2 and all(isinstance(z, (int, float)) for z in zb)
             and all(math.isfinite(z) for z in zb) and zb[0] < zb[1], "a (low, high) pair of finite heights, low < high")


@flax.struct.dataclass
class Detections:
    """One scan's detections, D slots: xy (D, 2) world centres (m, bias-corrected; 0 where invalid), valid (D,)
    bool, count (D,) int32 returns per detection, spread (D,) RMS distance (m) of its returns from their centroid,
    surface (D,) the share of its returns on a static surface (fraction; 0 where invalid). Valid slots come first,
    by decreasing count."""

    xy: jax.Array
    valid: jax.Array
    count: jax.Array
    spread: jax.Array
    surface: jax.Array


@flax.struct.dataclass
class TrackState:
    """K track slots, all at time t. x (K, 4) state [x, y, vx, vy] (m, m/s); cov (K, 4, 4) its covariance;
    alive (K,) bool (dead slots hold zeros and an identity covariance); confirmed (K,) bool (implies alive);
    hits (K,) int32 detections so far (saturating at confirm_hits); surface (K,) running on-surface share of its
    detections (fraction: the newborn's detection's share, then s <- s + surface_gain (share - s) per detection);
    t_update (K,) s of the last detection; ids (K,) int32 (-1 when dead; a new track gets the next one); next_id ()
    int32; t () s the states refer to."""

    x: jax.Array
    cov: jax.Array
    alive: jax.Array
    confirmed: jax.Array
    hits: jax.Array
    surface: jax.Array
    t_update: jax.Array
    ids: jax.Array
    next_id: jax.Array
    t: jax.Array


def _f32(x):
    return jnp.asarray(x, jnp.float32)


# ---------------------------------------------------------------------------------------------- candidate returns


def candidates(cfg: TrackerConfig, points: jax.Array, hit: jax.Array, explained: jax.Array) -> jax.Array:
    """(R,) bool: returns that may lie on a mover: ``hit`` (R,), not ``explained`` (R,) by the static world, and
    with world height ``points[:, 2]`` (points (R, 3) m, world frame) inside ``cfg.z_band``."""
    z = points[:, 2]
    return hit & ~explained & (z >= cfg.z_band[0]) & (z <= cfg.z_band[1])


def explained_by_map(map_cfg: local_map.MapConfig, m: local_map.LocalMap, points: jax.Array,
                     slack: tuple[int, int, int] = (1, 1, 1), occupied_above: float = 0.0,
                     unobserved: bool = True) -> jax.Array:
    """(R,) bool: world points (R, 3) m that the map ``m`` explains: points outside the map, points in a voxel
    never observed (when ``unobserved``), and points where some voxel within ``slack`` (x, y, z) voxels (a block
    of (2 s + 1) voxels per axis, its own voxel included) has log-odds above ``occupied_above``. Use the map as it
    was before this scan was integrated (see the module docstring for the failure modes).

    One voxel of slack absorbs the rounding of returns on static surfaces; more also hides movers near their own
    start-up marks (see the module docstring) for longer."""
    shape = np.asarray(map_cfg.shape)
    ijk = jnp.floor((points - m.origin) / map_cfg.resolution).astype(jnp.int32)
    offsets = np.stack(np.meshgrid(*[np.arange(-s, s + 1) for s in slack], indexing="ij"), -1).reshape(-1, 3)
    offsets = np.concatenate([np.zeros((1, 3), int), offsets[np.any(offsets != 0, axis=1)]])  # own voxel first
    nb = ijk[:, None, :] + offsets[None]  # (R, n, 3)
    nb_in = jnp.all((nb >= 0) & (nb < shape), axis=-1)
    logodds, observed = m.logodds.ravel(), m.observed.ravel()
    nb_flat = jnp.ravel_multi_index(tuple(jnp.moveaxis(nb, -1, 0)), map_cfg.shape, mode="clip")
    near_occupied = jnp.any(nb_in & (logodds[nb_flat] > occupied_above), axis=1)
    own = nb_flat[:, 0]
    known = nb_in[:, 0] & (observed[own] | (not unobserved))
    return ~known | near_occupied


# ------------------------------------------------------------------------------------------------------- detection


def centroid_bias(radius, dist, nodes: int = 64) -> jax.Array:
    """Mean distance (m) by which the returns of a vertical cylinder of ``radius`` m, seen from a sensor ``dist`` m
    from its axis (horizontally) with rays evenly spread in bearing, lie nearer the sensor than the axis; broadcasts
    over array arguments. pi r / 4 for dist >> r; 0 when radius is 0. Midpoint rule over ``nodes`` bearings."""
    r = _f32(radius)
    d = jnp.maximum(_f32(dist), 1.001 * r)
    half = jnp.arcsin(jnp.where(d > 0, r / jnp.where(d > 0, d, 1.0), 0.0))
    u = (jnp.arange(nodes, dtype=jnp.float32) + 0.5) / nodes * 2 - 1  # (nodes,) in (-1, 1)
    th = u * half[..., None]
    s = jnp.sin(th)
    t = d[..., None] * jnp.cos(th) - jnp.sqrt(jnp.maximum(r[..., None] ** 2 - (d[..., None] * s) ** 2, 0.0))
    return jnp.mean(d[..., None] - t * jnp.cos(th), axis=-1)


def label_components(occupied: jax.Array, max_iters: int) -> jax.Array:
    """8-connected components of ``occupied`` (G, G) bool: (G, G) int32, each occupied cell's label is the smallest
    flat index of a cell of its component (G * G for empty cells). Exact once propagation converges (it stops as
    soon as a round changes nothing); capped at ``max_iters`` rounds, a long component may keep several labels, but
    two components never share one."""
    g0, g1 = occupied.shape
    big = g0 * g1
    init = jnp.where(occupied, jnp.arange(big, dtype=jnp.int32).reshape(g0, g1), big)

    def round_(lab):
        pad = jnp.pad(lab, 1, constant_values=big)
        nb = jnp.min(jnp.stack([pad[1 + di:1 + di + g0, 1 + dj:1 + dj + g1]
                                for di in (-1, 0, 1) for dj in (-1, 0, 1)]), axis=0)
        lab = jnp.where(occupied, nb, big)
        flat = lab.ravel()
        jumped = flat[jnp.minimum(flat, big - 1)].reshape(g0, g1)  # pointer jumping: a label's own label
        return jnp.where(occupied, jnp.minimum(lab, jumped), big)

    def cond(c):
        i, _, changed = c
        return changed & (i < max_iters)

    def body(c):
        i, lab, _ = c
        new = round_(lab)
        return i + 1, new, jnp.any(new != lab)

    return jax.lax.while_loop(cond, body, (jnp.int32(0), init, jnp.bool_(True)))[1]


def detect(cfg: TrackerConfig, points: jax.Array, candidate: jax.Array, sensor_origin: jax.Array,
           on_surface: jax.Array | None = None) -> Detections:
    """Cluster the ``candidate`` (R,) bool returns among world ``points`` (R, 3) m of one scan taken from
    ``sensor_origin`` (3,) m into at most ``cfg.max_detections`` :class:`Detections`; ``on_surface`` (R,) bool
    (default none) flags the returns counted in each detection's ``surface`` share.

    The grid of ``grid_cells`` square cells of ``cell`` m is centred on the sensor (snapped to the cell lattice, so
    the clusters do not depend on sub-cell sensor motion); candidates outside it are dropped."""
    g, c = cfg.grid_cells, cfg.cell
    centre = jnp.round(sensor_origin[:2] / c) * c
    corner = centre - 0.5 * g * c
    rel = points[:, :2] - centre  # coordinates relative to the grid centre keep the float32 sums accurate
    ij = jnp.floor((points[:, :2] - corner) / c).astype(jnp.int32)
    inside = candidate & jnp.all((ij >= 0) & (ij < g), axis=-1)
    flat = jnp.where(inside, ij[:, 0] * g + ij[:, 1], 0)
    occupied = jnp.zeros(g * g, bool).at[jnp.where(inside, flat, g * g)].set(True, mode="drop").reshape(g, g)
    labels = label_components(occupied, cfg.label_iters).ravel()
    seg = jnp.where(inside, labels[flat], g * g)  # the component of each return; g * g: none (dropped)

    def sums(v):
        return jnp.zeros((g * g, *v.shape[1:]), v.dtype).at[seg].add(v, mode="drop")

    n = sums(jnp.ones_like(seg))
    n_surface = sums(jnp.zeros_like(seg) if on_surface is None else on_surface.astype(seg.dtype))
    s = sums(rel)
    ss = sums(jnp.sum(rel * rel, -1))
    nf = jnp.maximum(n, 1).astype(jnp.float32)
    mean = s / nf[:, None]
    spread = jnp.sqrt(jnp.maximum(ss / nf - jnp.sum(mean * mean, -1), 0.0))
    ok = (n >= cfg.min_points) & (spread <= cfg.max_spread) & (spread >= cfg.min_spread)
    top, idx = jax.lax.top_k(jnp.where(ok, n, -1), cfg.max_detections)
    valid = top >= cfg.min_points
    raw = mean[idx] + centre  # (D, 2) world centroids
    # Bias: move each centroid away from the sensor by the near-side offset of a cylinder at that distance.
    away = raw - sensor_origin[:2]
    d0 = jnp.linalg.norm(away, axis=-1)
    unit = away / jnp.maximum(d0, 1e-6)[:, None]
    r = cfg.object_radius
    bias = centroid_bias(r, d0 + math.pi * r / 4)
    bias = centroid_bias(r, d0 + bias)
    xy = jnp.where(valid[:, None], raw + jnp.where(d0 > 1e-6, bias, 0.0)[:, None] * unit, 0.0)
    share = jnp.where(valid, n_surface[idx] / jnp.maximum(top, 1), 0.0).astype(jnp.float32)
    return Detections(xy, valid, jnp.where(valid, top, 0).astype(jnp.int32), jnp.where(valid, spread[idx], 0.0), share)


# ---------------------------------------------------------------------------------------------------- Kalman filter


def cv_predict(cfg: TrackerConfig, x: jax.Array, cov: jax.Array, dt) -> tuple[jax.Array, jax.Array]:
    """Constant-velocity prediction of state x (4,) [x, y, vx, vy] and covariance cov (4, 4) over dt () s:
    x <- F x, P <- F P F^T + Q with piecewise-constant white acceleration of std ``accel_noise`` per axis,
    Q = q^2 G G^T, G = [dt^2 / 2, dt] per axis."""
    dt = _f32(dt)
    eye, zero = jnp.eye(2, dtype=jnp.float32), jnp.zeros((2, 2), jnp.float32)
    f = jnp.block([[eye, dt * eye], [zero, eye]])
    q = cfg.accel_noise ** 2
    qm = q * jnp.block([[dt ** 4 / 4 * eye, dt ** 3 / 2 * eye], [dt ** 3 / 2 * eye, dt ** 2 * eye]])
    p = f @ cov @ f.T + qm
    return f @ x, 0.5 * (p + p.T)


def cv_update(cfg: TrackerConfig, x: jax.Array, cov: jax.Array, z: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Kalman update of state x (4,) / cov (4, 4) with a position measurement z (2,) m of std ``meas_noise``:
    H = [I 0], S = H P H^T + R, K = P H^T S^-1, x <- x + K (z - H x), P <- (I - K H) P (I - K H)^T + K R K^T."""
    h = jnp.eye(2, 4, dtype=jnp.float32)
    rm = cfg.meas_noise ** 2 * jnp.eye(2, dtype=jnp.float32)
    s = h @ cov @ h.T + rm
    k = jnp.linalg.solve(s, h @ cov).T  # P H^T S^-1 (S and P symmetric)
    a = jnp.eye(4, dtype=jnp.float32) - k @ h
    p = a @ cov @ a.T + k @ rm @ k.T
    return x + k @ (z - h @ x), 0.5 * (p + p.T)


# --------------------------------------------------------------------------------------------------------- tracks


def init_tracks(cfg: TrackerConfig, t=0.0) -> TrackState:
    """No track, at time t () s."""
    k = cfg.max_tracks
    return TrackState(
        x=jnp.zeros((k, 4), jnp.float32), cov=jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (k, 4, 4)),
        alive=jnp.zeros(k, bool), confirmed=jnp.zeros(k, bool), hits=jnp.zeros(k, jnp.int32),
        surface=jnp.zeros(k, jnp.float32), t_update=jnp.full(k, _f32(t)), ids=jnp.full(k, -1, jnp.int32), next_id=jnp.int32(0), t=_f32(t))


def _greedy(cost: jax.Array) -> jax.Array:
    """(K,) int32 detection assigned to each row of ``cost`` (K, D) (inf = forbidden), -1 for none: repeatedly
    the globally cheapest remaining pair (ties: lowest flat index), one detection per track."""
    k, d = cost.shape

    def step(_, c):
        cost, assign = c
        flat = jnp.argmin(cost)
        i, j = flat // d, flat % d
        ok = jnp.isfinite(cost.ravel()[flat])
        assign = jnp.where(ok, assign.at[i].set(j.astype(jnp.int32)), assign)
        cost = jnp.where(ok, cost.at[i, :].set(jnp.inf).at[:, j].set(jnp.inf), cost)
        return cost, assign

    return jax.lax.fori_loop(0, min(k, d), step, (cost, jnp.full(k, -1, jnp.int32)))[1]


def update(cfg: TrackerConfig, state: TrackState, det: Detections, t) -> TrackState:
    """The tracks after the detections ``det`` of a scan taken at time t () s (t >= state.t; an earlier t is
    treated as state.t): predict, associate, update, confirm, delete, merge, give birth (module docstring)."""
    t = jnp.maximum(_f32(t), state.t)
    k = cfg.max_tracks
    x, cov = jax.vmap(cv_predict, (None, 0, 0, None))(cfg, state.x, state.cov, t - state.t)

    gap = jnp.linalg.norm(x[:, None, :2] - det.xy[None], axis=-1)  # (K, D)
    allowed = state.alive[:, None] & det.valid[None] & (gap <= cfg.gate)
    assign = _greedy(jnp.where(allowed, gap, jnp.inf))
    matched = assign >= 0
    z = det.xy[jnp.maximum(assign, 0)]
    xu, cu = jax.vmap(cv_update, (None, 0, 0, 0))(cfg, x, cov, z)
    x = jnp.where(matched[:, None], xu, x)
    cov = jnp.where(matched[:, None, None], cu, cov)
    hits = jnp.where(matched, jnp.minimum(state.hits + 1, cfg.confirm_hits), state.hits)
    surface = jnp.where(matched, state.surface + cfg.surface_gain * (det.surface[jnp.maximum(assign, 0)] - state.surface),
                        state.surface)
    t_update = jnp.where(matched, t, state.t_update)
    confirmed = state.confirmed | (state.alive & (hits >= cfg.confirm_hits))

    # Deletion: too long unseen, or too close to a stronger track (confirmed, then more hits, then lower id).
    age = t - t_update
    alive = state.alive & (age <= jnp.where(confirmed, cfg.max_coast, cfg.tentative_coast))
    rank = confirmed.astype(jnp.int32) * (cfg.confirm_hits + 1) + hits
    near = jnp.linalg.norm(x[:, None, :2] - x[None, :, :2], axis=-1) < cfg.merge_distance
    stronger = (rank[None] > rank[:, None]) | ((rank[None] == rank[:, None]) & (state.ids[None] < state.ids[:, None]))
    alive &= ~jnp.any(alive[None] & near & stronger & ~jnp.eye(k, dtype=bool), axis=1)

    # Births: unassigned detections away from every live track and from every larger detection.
    used = jnp.zeros(det.valid.shape, bool).at[jnp.where(matched, assign, det.valid.shape[0])].set(True, mode="drop")
    to_track = jnp.linalg.norm(det.xy[:, None] - x[None, :, :2], axis=-1)
    clear = ~jnp.any(alive[None] & (to_track < cfg.merge_distance), axis=1)
    dd = jnp.linalg.norm(det.xy[:, None] - det.xy[None], axis=-1)
    order = jnp.arange(det.valid.shape[0])
    bigger = det.valid[None] & (order[None] < order[:, None])  # valid detections are sorted by count
    clear &= ~jnp.any(bigger & (dd < cfg.merge_distance), axis=1)
    born = det.valid & ~used & clear
    free_slots = jnp.nonzero(~alive, size=k, fill_value=k)[0]  # (K,) free slots first, ascending
    birth_rank = jnp.cumsum(born) - 1
    slot = jnp.where(born & (birth_rank < jnp.sum(~alive)), free_slots[jnp.clip(birth_rank, 0, k - 1)], k)
    new = jnp.zeros(k, bool).at[slot].set(True, mode="drop")
    src = jnp.zeros(k, jnp.int32).at[slot].set(jnp.arange(det.valid.shape[0], dtype=jnp.int32), mode="drop")
    newborn_rank = jnp.cumsum(new) - 1

    var = jnp.asarray([cfg.meas_noise ** 2] * 2 + [cfg.init_vel_std ** 2] * 2, jnp.float32)
    x = jnp.where(new[:, None], jnp.concatenate([det.xy[src], jnp.zeros((k, 2), jnp.float32)], -1), x)
    cov = jnp.where(new[:, None, None], jnp.diag(var), cov)
    hits = jnp.where(new, 1, hits)
    surface = jnp.where(new, det.surface[src], surface)
    confirmed = jnp.where(new, cfg.confirm_hits <= 1, confirmed)
    t_update = jnp.where(new, t, t_update)
    ids = jnp.where(new, state.next_id + newborn_rank.astype(jnp.int32), state.ids)
    alive |= new

    # Dead slots hold neutral values, so nothing stale or non-finite survives in them.
    eye = jnp.eye(4, dtype=jnp.float32)
    return TrackState(
        x=jnp.where(alive[:, None], x, 0.0), cov=jnp.where(alive[:, None, None], cov, eye), alive=alive,
        confirmed=confirmed & alive, hits=jnp.where(alive, hits, 0), surface=jnp.where(alive, surface, 0.0), t_update=jnp.where(alive, t_update, t),
        ids=jnp.where(alive, ids, -1), next_id=state.next_id + jnp.sum(new).astype(jnp.int32), t=t)


def _moving(cfg: TrackerConfig, state: TrackState) -> jax.Array:
    """(K,) bool: tracks at least ``min_speed`` fast."""
    return jnp.sum(state.x[:, 2:] ** 2, -1) >= cfg.min_speed ** 2


def predicted(cfg: TrackerConfig, state: TrackState, t) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The reported tracks (confirmed, at least ``min_speed`` fast, running on-surface share at most
    ``max_surface_share``) at time t () s (constant velocity from ``state.t``, either direction): xy (K, 2) m,
    vel (K, 2) m/s, valid (K,) bool; zeros where not valid. The closed loop's ``Movers(xy, vel, seen)``."""
    valid = state.alive & state.confirmed & _moving(cfg, state) & (state.surface <= cfg.max_surface_share)
    xy = state.x[:, :2] + state.x[:, 2:] * (_f32(t) - state.t)
    return jnp.where(valid[:, None], xy, 0.0), jnp.where(valid[:, None], state.x[:, 2:], 0.0), valid


def on_tracks(cfg: TrackerConfig, state: TrackState, points: jax.Array, hit: jax.Array, t) -> jax.Array:
    """(R,) bool: returns (world points (R, 3) m, ``hit`` (R,)) in the height band within ``object_radius +
    claim_margin`` m (horizontally) of a live track (tentative ones, and confirmed ones at least ``min_speed`` fast)
    predicted to time t () s. Integrate
    the map with ``mark=~on_tracks(...)``, so that it does not learn the movers the tracker follows."""
    xy = state.x[:, :2] + state.x[:, 2:] * (_f32(t) - state.t)
    d = jnp.linalg.norm(points[:, None, :2] - xy[None], axis=-1)  # (R, K)
    z = points[:, 2]
    band = (z >= cfg.z_band[0]) & (z <= cfg.z_band[1])
    claims = state.alive & (~state.confirmed | _moving(cfg, state))
    return hit & band & jnp.any(claims[None] & (d <= cfg.object_radius + cfg.claim_margin), axis=1)


def track_scan(cfg: TrackerConfig, map_cfg: local_map.MapConfig, state: TrackState, m: local_map.LocalMap,
               points: jax.Array, hit: jax.Array, sensor_origin: jax.Array, t
               ) -> tuple[TrackState, Detections, jax.Array]:
    """One scan through the whole pipeline, with the map ``m`` as it was before this scan: world ``points``
    (R, 3) m, ``hit`` (R,) bool, taken from ``sensor_origin`` (3,) m at time t () s. Returns the new tracks, the
    scan's detections and ``mark`` (R,) bool, the returns that may mark the map (pass it to
    :func:`~omega_jax.mapping.local_map.integrate` / ``integrate_cloud`` for this scan)."""
    explained = explained_by_map(map_cfg, m, points, (cfg.slack,) * 3, cfg.explain_logodds)
    if cfg.claimed_candidates:
        strong = explained_by_map(map_cfg, m, points, (cfg.slack,) * 3, cfg.claim_logodds, unobserved=False)
        explained = jnp.where(on_tracks(cfg, state, points, hit, t), strong, explained)
    cand = candidates(cfg, points, hit, explained)
    on_surface = explained_by_map(map_cfg, m, points, (cfg.surface_slack,) * 3, cfg.explain_logodds,
                                  unobserved=False)
    det = detect(cfg, points, cand, sensor_origin, on_surface)
    state = update(cfg, state, det, t)
    return state, det, ~on_tracks(cfg, state, points, hit, t)
