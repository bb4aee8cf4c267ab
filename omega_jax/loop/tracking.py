"""The loop's knowledge of the movers: sightings, a tracker's memory, and what the planner gets of them.

Three sources (``MoverConfig.source``). ``"oracle"`` (a labelled ground-truth bound): the simulator's mover states
stand in for a tracker; a mover counts as seen when a return of the mover class lies on it, and is then known
exactly (position, velocity), as a perfect track would be; a track out of sight coasts at its last velocity for
``MoverConfig.memory`` s. ``"oracle_all"`` (the bound of any sensor and tracker): every mover counts as seen at
every tick, wherever it is. ``"tracker"``: the tracks of :mod:`omega_jax.mapping.tracker`, built from the scans'
returns alone, enter here as :class:`Movers` (its confirmed tracks). Shapes are one world's; M is the number of
tracks (``LoopConfig.num_tracks``), K = ``LoopConfig.num_planner_movers``.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from omega_jax.loop.config import LoopConfig
from omega_jax.sim import worlds

__all__ = ["Movers", "Tracks", "seen_movers", "no_tracks", "update_tracks", "tracked_movers", "planner_movers",
           "mover_sweep"]


@flax.struct.dataclass
class Movers:
    """Movers of one world as a tracker reports them: xy (M, 2) m, vel (M, 2) m/s, seen (M,) bool."""

    xy: jax.Array
    vel: jax.Array
    seen: jax.Array


@flax.struct.dataclass
class Tracks:
    """The tracker's memory of one world's movers: xy (M, 2) m and vel (M, 2) m/s when each was last seen, at
    t_seen (M,) s (-inf: never)."""

    xy: jax.Array
    vel: jax.Array
    t_seen: jax.Array


def seen_movers(cfg: LoopConfig, xy: jax.Array, vel: jax.Array, points: jax.Array, hit: jax.Array,
                cls: jax.Array) -> Movers:
    """The movers at ``xy`` (M, 2) m moving at ``vel`` (M, 2) m/s that a scan (world points (R, 3), hit (R,),
    class (R,)) saw: some mover-class return within 0.1 m of a mover's surface (source ``"oracle_all"``: all)."""
    if cfg.movers.source == "oracle_all":
        return Movers(xy, vel, jnp.ones(xy.shape[0], bool))
    mover = hit & (cls == worlds.CLASS_NAMES.index("mover"))
    d = jnp.linalg.norm(points[None, :, :2] - xy[:, None], axis=-1)
    return Movers(xy, vel, jnp.any(mover[None] & (d < cfg.sim.world.mover_radius + 0.1), axis=1))


def no_tracks(num_movers: int) -> Tracks:
    """A tracker that has seen none of ``num_movers`` movers."""
    zeros = jnp.zeros((num_movers, 2), jnp.float32)
    return Tracks(zeros, zeros, jnp.full(num_movers, -jnp.inf, jnp.float32))


def update_tracks(tracks: Tracks, sighting: Movers, t: jax.Array) -> Tracks:
    """The tracker's memory after the movers of ``sighting`` were seen at time t (s)."""
    seen = sighting.seen
    return Tracks(jnp.where(seen[:, None], sighting.xy, tracks.xy), jnp.where(seen[:, None], sighting.vel, tracks.vel),
                  jnp.where(seen, t, tracks.t_seen))


def tracked_movers(cfg: LoopConfig, tracks: Tracks, t: jax.Array) -> Movers:
    """The movers as the tracker reports them at time t (s): those seen within ``movers.memory`` s, each where it
    was last seen moved on at the velocity it had then."""
    age = t - tracks.t_seen
    xy = tracks.xy + tracks.vel * jnp.minimum(age, cfg.movers.memory)[:, None]
    return Movers(xy, tracks.vel, age <= cfg.movers.memory)


def planner_movers(cfg: LoopConfig, movers: Movers, pos: jax.Array) -> jax.Array:
    """(K, 5) the planner's movers, K = min(``movers.max_count``, M): the seen ones nearest to ``pos`` (3,) with their
    collision radius (theirs plus the planner's robot radius); unseen ones far away, where they cost nothing."""
    xy = jnp.where(movers.seen[:, None], movers.xy, 1e4)
    dist2 = jnp.sum((xy - pos[:2]) ** 2, -1)
    nearest = jnp.argsort(dist2)[: cfg.num_planner_movers]
    radius = jnp.full(nearest.shape, cfg.sim.world.mover_radius + cfg.planner.robot_radius + cfg.movers.clearance)
    if cfg.movers.give_way > 0:
        # A robot within a mover's radius could plan nothing (every curve starts with a hit), and beside a fast
        # one no robot from rest can keep its distance: the radius is cut below the distance by what the mover
        # closes in give_way seconds, never below the hull's contact distance.
        contact = cfg.sim.world.mover_radius + cfg.sim.robot.hull_radius
        dist = jnp.sqrt(dist2[nearest])
        away = (xy[nearest] - pos[:2]) / jnp.maximum(dist, 1e-6)[:, None]
        closing = jnp.maximum(-jnp.sum(movers.vel[nearest] * away, -1), 0.0)
        radius = jnp.minimum(radius, jnp.maximum(dist - 0.05 - closing * cfg.movers.give_way, contact))
    return jnp.concatenate([xy[nearest], movers.vel[nearest], radius[:, None]], -1)


def mover_sweep(cfg: LoopConfig, origin: jax.Array, movers: Movers) -> jax.Array:
    """(X, Y, Z) bool: voxels of the map at ``origin`` (3,) whose column centre lies within the mover radius of
    a seen mover's path over the next ``movers.horizon`` s (movers span the map's full height)."""
    nx, ny, _ = cfg.map.shape
    ij = jnp.stack(jnp.meshgrid(jnp.arange(nx), jnp.arange(ny), indexing="ij"), -1)
    centres = origin[:2] + (ij + 0.5) * cfg.map.resolution  # (X, Y, 2)
    seg = movers.vel * cfg.movers.horizon  # (M, 2)
    rel = centres[None] - movers.xy[:, None, None]  # (M, X, Y, 2)
    u = jnp.sum(rel * seg[:, None, None], -1) / jnp.maximum(jnp.sum(seg**2, -1), 1e-9)[:, None, None]
    gap = rel - jnp.clip(u, 0.0, 1.0)[..., None] * seg[:, None, None]
    cols = jnp.any(movers.seen[:, None, None] & (jnp.sum(gap**2, -1) <= cfg.sim.world.mover_radius**2), axis=0)
    return jnp.broadcast_to(cols[..., None], cfg.map.shape)
