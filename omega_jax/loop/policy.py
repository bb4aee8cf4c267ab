"""The loop's replanning policy for one world: where a plan starts and aims, whether the current trajectory is
still safe, where a robot holds when planning fails, and the controller's splines of plans.

Every function reads one world (no leading world axis) and the planner's inflated map of its local map. The
planner's grid has its z origin set so that the centre of its layer 0 is the wheels' driving height
(``planning.inflated_map``'s convention): with the map floor at z = 0 and 0.1 m voxels that shifts the voxel
contents up by 0.05 m, well inside the robot-radius inflation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from omega_jax.loop.config import LoopConfig
from omega_jax.loop.tracking import Movers, mover_sweep, planner_movers
from omega_jax.mapping import local_map
from omega_jax.planning import inflated_map, planner
from omega_jax.planning.movers import dynamic_hits, least_gaps, mover_gaps
from omega_jax.sim import control

__all__ = ["hold_spline", "spline_from_plan", "spline_from_guide", "spline_clear", "planner_grid", "inflated_grid",
           "local_target", "target_velocity", "escape_start", "evade_point", "hold_point", "trajectory_unsafe",
           "planner_inputs"]


def hold_spline(cfg: LoopConfig, pos: jax.Array, ground: jax.Array, start: jax.Array | None = None) -> control.Spline:
    """A trajectory that stays at ``pos`` (3,), on the ground or hovering; with ``start`` (3,) and
    ``safety.hold_speed``, one that first goes from ``start`` to ``pos`` in a straight line at that mean speed,
    from rest to rest (the control points step evenly between three copies of each end)."""
    n = cfg.planner.num_ctrl
    if start is None or cfg.safety.hold_speed == 0:
        return control.Spline(jnp.broadcast_to(pos, (n, 3)).astype(jnp.float32), jnp.asarray(0.5, jnp.float32),
                              jnp.full(n - 3, ground))
    s = jnp.clip((jnp.arange(n) - 2.0) / (n - 5), 0.0, 1.0)[:, None]
    dt = jnp.maximum(jnp.linalg.norm(pos - start) / (cfg.safety.hold_speed * (n - 3)), 0.02)
    return control.Spline((start + s * (pos - start)).astype(jnp.float32), dt.astype(jnp.float32),
                          jnp.full(n - 3, ground))


def spline_from_plan(res: planner.PlanResult) -> control.Spline:
    """The controller's spline of a plan: padding rows repeat the last valid control point (the end at rest); a
    segment is driven on the ground when none of its four control points is airborne."""
    n = res.control_points.shape[0]
    last = jnp.sum(res.mask.astype(jnp.int32)) - 1
    rows = jnp.minimum(jnp.arange(n), last)
    air = res.air[rows]
    ground = ~jnp.any(jnp.stack([air[i : i + n - 3] for i in range(4)]), axis=0)
    return control.Spline(res.control_points[rows], res.dt, ground)


def spline_from_guide(cfg: LoopConfig, path, floor: jax.Array) -> control.Spline:
    """The search's path (``KinoPath``: G samples at uniform times) as the controller's spline: num_ctrl samples
    as control points over its duration; segments above ``ground_judge`` fly."""
    n = cfg.planner.num_ctrl
    idx = jnp.round(jnp.linspace(0, path.samples.shape[0] - 1, n)).astype(jnp.int32)
    ctrl = path.samples[idx]
    air = ctrl[:, 2] > floor + cfg.planner.ground_judge
    ground = ~jnp.any(jnp.stack([air[i : i + n - 3] for i in range(4)]), axis=0)
    return control.Spline(ctrl, jnp.maximum(path.duration, 0.5) / (n - 3), ground)


def spline_clear(cfg: LoopConfig, om: inflated_map.OccupancyMap, spline: control.Spline,
                 samples: int = 48) -> jax.Array:
    """Whether the whole of ``spline`` stays out of the inflated map."""
    ts = jnp.linspace(0.0, spline.duration, samples)
    pos = jax.vmap(lambda u: control.reference_at(spline, u).pos)(ts)
    pos = pos.at[:, 2].set(jnp.maximum(pos[:, 2], inflated_map.floor_height(om)))
    return ~jnp.any(inflated_map.is_occupied(om, pos))


def planner_grid(cfg: LoopConfig, m: local_map.LocalMap) -> tuple[jax.Array, jax.Array]:
    """The planner's raw occupancy (X, Y, Z) bool and origin (3,) m of a local map (see the module doc)."""
    z0 = cfg.sim.robot.wheel_radius - cfg.map.resolution / 2
    return local_map.occupied(m), m.origin.at[2].set(z0)


def inflated_grid(cfg: LoopConfig, occupancy: jax.Array, origin: jax.Array) -> inflated_map.OccupancyMap:
    """The planner's inflated map of raw ``occupancy`` (X, Y, Z) bool at ``origin`` (3,) m."""
    p = cfg.planner
    return inflated_map.make_map(occupancy, origin, cfg.map.resolution, p.robot_radius, p.max_inflation_voxels)


def local_target(cfg: LoopConfig, om: inflated_map.OccupancyMap, pos: jax.Array, goal: jax.Array,
                 skip: jax.Array, movers: jax.Array | None = None, known: jax.Array | None = None) -> jax.Array:
    """(3,) the planner's goal: the goal when within ``targets.horizon``, else the point ``targets.horizon``
    toward it on the ground; if that is occupied, a free candidate nearer, beside it or above it (ground first).
    ``skip`` (int) passes over that many free candidates (modulo their number): after failed plans the next attempt aims
    elsewhere, as EGO-Planner's random waypoint after failures does. With ``movers`` (``planner.plan``'s (M, 5)),
    free also means no mover comes within ``targets.clearance`` of the point in the next ``targets.mover_time``
    seconds (each plan ends at rest there), when any candidate is so free. With ``known`` (the map's observed
    or network-completed voxels, (X, Y, Z) bool on ``om``'s grid), a candidate other than the goal more than
    ``targets.unseen_drop`` below ``pos`` is free only where known."""
    d = (goal - pos)[:2]
    dist = jnp.linalg.norm(d)
    ahead = d / jnp.maximum(dist, 1e-6)
    side = jnp.array([-ahead[1], ahead[0]])
    reach = jnp.minimum(dist, cfg.targets.horizon)
    floor = inflated_map.floor_height(om)
    top = om.origin[2] + (cfg.map.shape[2] - cfg.planner.max_inflation_voxels - 1) * cfg.map.resolution
    along = jnp.array([1.0, 0.75, 0.5])
    lateral = jnp.array([0.0, 0.6, -0.6, 1.2, -1.2])
    heights = jnp.array([0.0, 1.2, 2.4])
    a, l, h = (x.ravel() for x in jnp.meshgrid(along, lateral, heights, indexing="ij"))
    order = jnp.argsort(h * 100 + jnp.arange(h.shape[0]), stable=True)  # every ground candidate before any aerial
    a, l, h = a[order], l[order], h[order]
    xy = pos[:2] + (a * reach)[:, None] * ahead + l[:, None] * side
    cand = jnp.concatenate([xy, jnp.minimum(floor + h, top)[:, None]], -1)
    cand = jnp.concatenate([jnp.concatenate([goal[:2], floor[None]])[None], cand])
    # Free with a margin: a target on the edge of the inflated map leaves the back end no room to converge.
    ring = cfg.targets.clearance * jnp.array([[0.0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]])
    ok = ~jnp.any(inflated_map.is_occupied(om, cand[:, None] + ring), axis=1)
    if known is not None:
        ok &= (cand[:, 2] >= pos[2] - cfg.targets.unseen_drop) | inflated_map.grid_value(om, known, cand, False)
    ok = ok.at[0].set(~inflated_map.is_occupied(om, cand[0]) & (dist <= cfg.targets.horizon))
    if movers is not None and cfg.targets.mover_time > 0:
        clear = ok & (least_gaps(movers, cand[:, :2], cfg.targets.mover_time, 7) >= cfg.targets.clearance)
        ok = jnp.where(jnp.any(clear), clear, ok)
    rank = jnp.cumsum(ok) - 1  # index of each free candidate among the free ones
    pick = ok & (rank == skip % jnp.maximum(jnp.sum(ok), 1))
    return jnp.where(jnp.any(ok), cand[jnp.argmax(pick)], cand[1])


def target_velocity(cfg: LoopConfig, om: inflated_map.OccupancyMap, target: jax.Array, goal: jax.Array) -> jax.Array:
    """(3,) m/s the plan's velocity at the local ``target`` (3,) m: ``targets.speed`` toward ``goal`` (3,) m, level,
    as EGO-Swarm's local target takes the global trajectory's velocity there; at rest (zeros) when the target
    is the goal or within braking distance of it, is not on the ground, or when the way on toward the goal,
    braking distance plus ``targets.clearance``, is not free in the inflated map (a robot that reaches the
    target with its plan's successors failing brakes beyond it)."""
    if cfg.targets.speed == 0:  # static config: the default loop computes nothing here
        return jnp.zeros(3, target.dtype)
    d = (goal - target)[:2]
    dist = jnp.linalg.norm(d)
    ahead = jnp.concatenate([d / jnp.maximum(dist, 1e-6), jnp.zeros(1)])
    brake = cfg.targets.speed**2 / (2 * cfg.planner.a_max)
    way = target + (brake + cfg.targets.clearance) * jnp.linspace(0.25, 1.0, 4)[:, None] * ahead
    grounded = target[2] <= inflated_map.floor_height(om) + 1e-3
    moving = (dist > brake + cfg.goal_radius) & grounded
    moving &= ~jnp.any(inflated_map.is_occupied(om, way))
    return jnp.where(moving, cfg.targets.speed, 0.0) * ahead


def _around(pos: jax.Array, radii: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Candidate points (K, 3) at ``pos``'s height on rings of ``radii`` (R,) m, 16 angles each, and their
    radius and angle (K,)."""
    angles = jnp.arange(16) * (2 * jnp.pi / 16)
    r, a = (x.ravel() for x in jnp.meshgrid(radii, angles, indexing="ij"))
    return pos + jnp.stack([r * jnp.cos(a), r * jnp.sin(a), jnp.zeros_like(r)], -1), r, a


def escape_start(cfg: LoopConfig, om: inflated_map.OccupancyMap, pos: jax.Array, toward: jax.Array) -> jax.Array:
    """(3,) the planner's start for a robot at ``pos``: pos itself when it is outside the inflated map, else the
    nearest free point at the same height within ``safety.escape_radius`` (of equally near ones, the one most toward
    ``toward``), else pos. The robot then stands within the inflation margin, not in the obstacle: EGO-style
    planners refuse such a start, and a robot that grazed the margin would stop there for good."""
    cand, r, a = _around(pos, cfg.safety.escape_radius * jnp.arange(1, 5) / 4)
    heading = jnp.arctan2(*(toward - pos)[1::-1])
    off = jnp.abs(jnp.mod(a - heading + jnp.pi, 2 * jnp.pi) - jnp.pi)  # angle from the heading, 0..pi
    score = jnp.where(inflated_map.is_occupied(om, cand), jnp.inf, r + 1e-3 * off)
    inside = inflated_map.is_occupied(om, pos) & (cfg.safety.escape_radius > 0)
    return jnp.where(inside & jnp.isfinite(jnp.min(score)), cand[jnp.argmin(score)], pos)


def evade_point(cfg: LoopConfig, om: inflated_map.OccupancyMap, pos: jax.Array, movers: jax.Array) -> jax.Array:
    """(3,) where a robot whose plan failed should hold: of ``pos`` and the points within ``safety.escape_radius``
    around it (4 radii x 16 angles, same height) outside the inflated map, the one whose least gap to the predicted
    movers (``planner.plan``'s (M, 5)) over the next ``safety.evade_time`` s is largest, gaps counted up to 0.5 m
    (beyond that every point is as good, and the nearest wins). Standing where a mover is about to pass gets the
    robot hit. With ``safety.hold_speed`` the gap of a point is the least along the way to it: the robot leaves
    ``pos`` at once and moves in a straight line at that speed, then stands there."""
    cand, r, _ = _around(pos, cfg.safety.escape_radius * jnp.arange(5) / 4)
    if cfg.safety.hold_speed == 0:
        least = least_gaps(movers, cand[:, :2], cfg.safety.evade_time, 9)
    else:
        def gaps_at(t):  # (K, M) at time t, each candidate's way covered at hold_speed
            done = jnp.minimum(t * cfg.safety.hold_speed / jnp.maximum(r, 1e-6), 1.0)
            return mover_gaps(movers, pos[:2] + done[:, None] * (cand[:, :2] - pos[:2]), jnp.full(r.shape, t))

        least = jnp.min(jax.vmap(gaps_at)(jnp.linspace(0.0, cfg.safety.evade_time, 9)), axis=(0, 2))
    least = jnp.minimum(least, 0.5)
    score = jnp.where(inflated_map.is_occupied(om, cand) & (r > 0), -jnp.inf, least - 1e-3 * r)
    return cand[jnp.argmax(score)]


def hold_point(cfg: LoopConfig, om: inflated_map.OccupancyMap, pos: jax.Array, ground: jax.Array,
               movers: jax.Array | None) -> tuple[jax.Array, jax.Array]:
    """(3,) where and () whether on its wheels a robot at ``pos`` (on the ground: ``ground``) holds when its plan
    failed and its trajectory is unsafe: ``pos`` without predicted movers (``planner.plan``'s (M, 5)) or with
    ``safety.evade_time`` 0, else :func:`evade_point`; with ``safety.evade_height``, a robot on its wheels whose
    evade point lies away from it hovers that high above the driving height over the point, where that is outside the
    inflated map."""
    if movers is None or cfg.safety.evade_time == 0:
        return pos, ground
    hold = evade_point(cfg, om, pos, movers)
    if cfg.safety.evade_height == 0:
        return hold, ground
    lifted = hold.at[2].set(inflated_map.floor_height(om) + cfg.safety.evade_height)
    fly = ground & (jnp.linalg.norm(hold[:2] - pos[:2]) > 0.05) & ~inflated_map.is_occupied(om, lifted)
    return jnp.where(fly, lifted, hold), ground & ~fly


def trajectory_unsafe(cfg: LoopConfig, om: inflated_map.OccupancyMap, spline: control.Spline, t: jax.Array,
                      movers: jax.Array | None = None) -> jax.Array:
    """Whether the next ``safety.time`` seconds of ``spline`` (at spline time t) cross the inflated map, or its
    next ``safety.mover_time`` seconds come within the collision radius of a mover (``planner.plan``'s movers
    (M, 5) at spline time t) predicted then."""

    def ahead(horizon):
        dt = jnp.linspace(0.0, horizon, cfg.safety.samples)
        pos = jax.vmap(lambda u: control.reference_at(spline, u).pos)(t + dt)
        return pos.at[:, 2].set(jnp.maximum(pos[:, 2], inflated_map.floor_height(om))), dt

    pos, _ = ahead(cfg.safety.time)
    unsafe = jnp.any(inflated_map.is_occupied(om, pos))
    if movers is None:
        return unsafe
    pos, dt = ahead(cfg.safety.mover_time)
    return unsafe | jnp.any(dynamic_hits(movers, pos, dt))


def planner_inputs(cfg: LoopConfig, m: local_map.LocalMap, movers: Movers | None,
                   pos: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array | None]:
    """What the planner gets of a world with local map ``m``, tracked ``movers`` (None: none tracked) and the
    robot at ``pos`` (3,) m: raw occupancy (X, Y, Z) bool, its origin (3,) m and the predicted movers (K, 5)
    (:func:`planner_movers`; None without predictions). With ``unknown.rule`` "occupied", voxels neither observed
    nor completed count as occupied beyond ``unknown.near`` m (horizontally) of the robot."""
    occ, origin = planner_grid(cfg, m)
    if cfg.unknown.rule == "occupied":
        centres = local_map.voxel_centres(cfg.map, m)
        far = jnp.linalg.norm(centres[..., :2] - pos[:2], axis=-1) > cfg.unknown.near
        occ = occ | (~local_map.known(m) & far)
    predicted = None
    if movers is not None:
        predicted = planner_movers(cfg, movers, pos) if cfg.predicts_movers else None
        if predicted is None or cfg.movers.in_map:
            occ = occ | mover_sweep(cfg, origin, movers)
    return occ, origin, predicted
