"""Energy-aware kinodynamic hybrid A* (Fast-Planner's search with the AGR flying cost), in JAX.

State (p, v) in R^6, input u = constant acceleration over ``tau`` seconds (double integrator):
p' = p + v tau + u tau^2 / 2, v' = v + u tau. Ground nodes (height above the floor <= ground_judge)
keep z on the floor and may only use a_z >= 0 (a_z = 0 drives, a_z > 0 takes off); an airborne child
that comes down to within ground_judge of the floor lands (z snapped to the floor, v_z = 0).

Edge cost (an energy integral; our own formulation, docs/deviations.md):
    (|u|^2 + w_time) tau  +  w_air tau [any sample airborne]  +  w_climb max(0, z' - z)
so the robot flies only when driving around costs more. Heuristic: Fast-Planner's closed-form
minimum-effort OBVP cost J(T) (energy-free), minimised over T >= T_bar on a log grid polished by
Newton steps (no quartic solver), times the tie breaker, weighted by lambda_heu.

Static shapes: a node pool of ``capacity`` rows and a dense voxel -> node table at the hashing
resolution (map resolution x ``hash_stride``); one node is popped per ``lax.while_loop`` step (argmin
of f over open nodes, lowest index on ties) and all children are expanded at once. Among siblings in
one voxel the lowest f wins (lowest input index on ties); a winner creates a node, or re-parents an
open node when its g is lower, and is dropped on a closed voxel. Near the goal a one-shot OBVP to
the goal is tried (samples checked in the map); the search ends when it is collision-free.

Moving obstacles (optional, :mod:`omega_jax.planning.movers`): every node keeps its time (tau per primitive), and a
primitive's or the shot's samples are also tested against the movers' predicted positions at their own
times, ``mover_margin`` beyond the collision radius (Fast-Planner's dynamic mode, without its time
index in the hash: a voxel reached once is closed for later arrivals, when a mover may have left it).
"""

from __future__ import annotations

import dataclasses
import itertools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.planning.inflated_map import OccupancyMap, floor_height, is_occupied
from omega_jax.planning.lane_pool import Loop, run
from omega_jax.planning.movers import dynamic_hits

__all__ = [
    "NO_PATH",
    "REACHED",
    "RUNNING",
    "KinoAstarConfig",
    "KinoPath",
    "SearchInput",
    "input_set",
    "kinodynamic_astar",
    "obvp_cost",
    "obvp_heuristic",
    "search_input",
    "search_loop",
]

RUNNING, REACHED, NO_PATH = 0, 1, 2
_EMPTY, _OPEN, _CLOSED = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class KinoAstarConfig:
    """Search parameters (units: m, s, m/s, m/s^2; costs in the edge-cost units above)."""

    v_max: float = 2.0
    a_max: float = 3.0
    tau: float = 0.5
    accel_levels: int = 3
    w_time: float = 10.0
    lambda_heu: float = 3.0
    tie_breaker: float = 1.0001
    w_air: float = 10.0
    w_climb: float = 10.0
    ground_judge: float = 0.1
    capacity: int = 2048
    max_expansions: int = 256
    check_num: int = 5
    shot_samples: int = 10
    near_end: float = 1.0
    hash_stride: int = 2
    path_capacity: int = 32
    guide_samples: int = 64
    heuristic_grid: int = 32
    newton_steps: int = 3
    mover_margin: float = 0.1
    """the search keeps this far (m) beyond a mover's collision radius (the back end then pushes it further)"""
    mover_time: float = 3.0
    """movers are tested up to this time (s) after the start (0: the search ignores them)"""


@flax.struct.dataclass
class KinoPath:
    """Search result. ``samples`` (G, 3) m: the path at G uniform times over ``duration`` s (padded with
    the goal when the search fails); ``cost``: edge costs + the shot's cost; ``status``: REACHED or NO_PATH;
    ``air_time`` s spent airborne along the node chain and shot."""

    status: jax.Array
    cost: jax.Array
    samples: jax.Array
    duration: jax.Array
    air_time: jax.Array
    expansions: jax.Array
    num_nodes: jax.Array


def input_set(cfg: KinoAstarConfig) -> np.ndarray:
    """All inputs (levels^3, 3) m/s^2, x slowest, in the order children are expanded."""
    levels = np.linspace(-cfg.a_max, cfg.a_max, cfg.accel_levels)
    return np.array(list(itertools.product(levels, levels, levels)), np.float32)


def _first_argmin(x: jax.Array) -> jax.Array:
    """Index of the smallest entry along the last axis, the lowest on ties (``jnp.argmin``), by two plain
    reductions: XLA's argmin is one variadic (value, index) reduction, which is slower on a CPU."""
    low = jnp.min(x, axis=-1, keepdims=True)
    n = x.shape[-1]
    return jnp.min(jnp.where(x == low, jnp.arange(n), n - 1), axis=-1)


def obvp_cost(t: jax.Array, dp: jax.Array, v0: jax.Array, v1: jax.Array, w_time: float) -> jax.Array:
    """Minimum of int |u|^2 dt + w_time T over double-integrator paths of duration t (...) s."""
    c1 = -12.0 * jnp.sum((v0 + v1) * dp, -1)
    c2 = 4.0 * jnp.sum(v0 * v0 + v0 * v1 + v1 * v1, -1)
    c3 = 12.0 * jnp.sum(dp * dp, -1)
    return c3 / t**3 + c1 / t**2 + c2 / t + w_time * t


def obvp_heuristic(dp: jax.Array, v0: jax.Array, v1: jax.Array, cfg: KinoAstarConfig):
    """min over T >= T_bar of obvp_cost, and the minimiser T. dp, v0, v1: (3,) -> (), ().

    T_bar = |dp|_inf / (0.5 v_max) (Fast-Planner's lower bound). A log grid up to T_bar + 8 s, then
    Newton steps on dJ/dT (derivatives by jax.grad), keeping the best point seen.
    """
    t_bar = jnp.maximum(jnp.max(jnp.abs(dp)) / (0.5 * cfg.v_max), 1e-2)
    grid = t_bar * jnp.exp(jnp.linspace(0.0, jnp.log1p(8.0 / t_bar), cfg.heuristic_grid))
    values = obvp_cost(grid, dp, v0, v1, cfg.w_time)
    best = _first_argmin(values)
    t, j = grid[best], values[best]

    def cost_t(tt):
        return obvp_cost(tt, dp, v0, v1, cfg.w_time)

    d1 = jax.grad(cost_t)
    d2 = jax.grad(d1)
    for _ in range(cfg.newton_steps):
        curvature = d2(t)
        step = jnp.where(curvature > 0, d1(t) / jnp.where(curvature > 0, curvature, 1.0), 0.0)
        t_new = jnp.maximum(t - step, t_bar)
        j_new = cost_t(t_new)
        better = j_new < j
        t, j = jnp.where(better, t_new, t), jnp.where(better, j_new, j)
    return j, t


def _shot(p0, v0, p1, v1, t, s):
    """Cubic OBVP position at times s (...,) on [0, t] from (p0, v0) to (p1, v1)."""
    dp = p1 - p0 - v0 * t
    dv = v1 - v0
    a = (-2.0 * dp + t * dv) / t**3
    b = (3.0 * dp - t * dv) / t**2
    s = s[..., None]
    return a * s**3 + b * s**2 + v0 * s + p0


@flax.struct.dataclass
class _Search:
    pos: jax.Array  # (M, 3)
    vel: jax.Array  # (M, 3)
    time: jax.Array  # (M,) s since the start
    g: jax.Array  # (M,)
    f: jax.Array  # (M,)
    parent: jax.Array  # (M,) int32
    state: jax.Array  # (M,) int8: empty, open, closed
    air: jax.Array  # (M,) bool: incoming primitive flew
    table: jax.Array  # (H,) int32 voxel -> node, -1 = none
    count: jax.Array
    status: jax.Array
    goal_node: jax.Array
    shot_time: jax.Array
    shot_cost: jax.Array
    shot_air: jax.Array
    expansions: jax.Array


def _hash_geometry(m: OccupancyMap, cfg: KinoAstarConfig):
    dims = tuple(-(-d // cfg.hash_stride) for d in m.occupied.shape)
    return dims, m.resolution * cfg.hash_stride


def _key(m: OccupancyMap, cfg: KinoAstarConfig, p: jax.Array):
    dims, cell = _hash_geometry(m, cfg)
    idx = jnp.clip(jnp.floor((p - m.origin) / cell).astype(jnp.int32), 0, jnp.array(dims) - 1)
    return (idx[..., 0] * dims[1] + idx[..., 1]) * dims[2] + idx[..., 2]


def _airborne(m: OccupancyMap, cfg: KinoAstarConfig, p: jax.Array) -> jax.Array:
    return p[..., 2] - floor_height(m) > cfg.ground_judge


def _mover_hits(cfg: KinoAstarConfig, movers, pts: jax.Array, t: jax.Array) -> jax.Array:
    return dynamic_hits(movers, pts, t, cfg.mover_margin) & (t <= cfg.mover_time)


def _try_shot(m, cfg, p, v, t0, goal, goal_vel, ground, movers):
    """One-shot OBVP from (p, v) at time t0 (s) to (goal, goal_vel): (collision-free, cost, duration, airborne)."""
    j, t = obvp_heuristic(goal - p, v, goal_vel, cfg)
    s = jnp.arange(1, cfg.shot_samples + 1) * (t / cfg.shot_samples)
    pts = _shot(p, v, goal, goal_vel, t, s)
    pts = pts.at[:, 2].set(jnp.maximum(pts[:, 2], ground))
    free = ~jnp.any(is_occupied(m, pts) | _mover_hits(cfg, movers, pts, t0 + s))
    air = jnp.any(_airborne(m, cfg, pts))
    climb = jnp.maximum(goal[2] - p[2], 0.0)
    cost = j + cfg.w_air * t * air + cfg.w_climb * climb
    return free, cost, t, air


def _expand(m: OccupancyMap, cfg: KinoAstarConfig, goal, goal_vel, movers, st: _Search, cur):
    """Children of node ``cur``: positions, velocities, g, f, air flags and validity (I,...)."""
    inputs = jnp.asarray(input_set(cfg))
    ground = floor_height(m)
    p, v = st.pos[cur], st.vel[cur]
    on_ground = ~_airborne(m, cfg, p)
    tau = cfg.tau
    frac = jnp.arange(1, cfg.check_num + 1) / cfg.check_num * tau
    pts = p + v * frac[:, None, None] + 0.5 * inputs * frac[:, None, None] ** 2  # (C, I, 3)
    pts = pts.at[..., 2].set(jnp.maximum(pts[..., 2], ground))
    child_p, child_v = pts[-1], v + inputs * tau
    lands = (child_p[:, 2] - ground <= cfg.ground_judge) & ~on_ground
    child_p = child_p.at[:, 2].set(jnp.where(lands, ground, child_p[:, 2]))
    child_v = child_v.at[:, 2].set(jnp.where(lands, 0.0, child_v[:, 2]))
    air = jnp.any(_airborne(m, cfg, pts), axis=0)
    valid = ~jnp.any(is_occupied(m, pts), axis=0)
    times = jnp.broadcast_to((st.time[cur] + frac)[:, None], pts.shape[:2])
    valid &= ~jnp.any(_mover_hits(cfg, movers, pts.reshape(-1, 3), times.reshape(-1)).reshape(pts.shape[:2]), axis=0)
    valid &= jnp.all(jnp.abs(child_v) <= cfg.v_max + 1e-4, axis=-1)
    valid &= ~(on_ground & (inputs[:, 2] < 0))
    valid &= _key(m, cfg, child_p) != _key(m, cfg, p)
    edge = (jnp.sum(inputs**2, -1) + cfg.w_time) * tau + cfg.w_air * tau * air
    edge += cfg.w_climb * jnp.maximum(child_p[:, 2] - p[2], 0.0)
    g = st.g[cur] + edge
    h = jax.vmap(lambda pp, vv: obvp_heuristic(goal - pp, vv, goal_vel, cfg)[0])(child_p, child_v)
    f = g + cfg.lambda_heu * cfg.tie_breaker * h
    return child_p, child_v, g, f, air, valid


def _insert_children(m, cfg, st: _Search, cur, children) -> _Search:
    child_p, child_v, g, f, air, valid = children
    n_in = child_p.shape[0]
    keys = _key(m, cfg, child_p)
    idx = jnp.arange(n_in)
    beaten = (keys[:, None] == keys[None, :]) & valid[None, :]
    beaten &= (f[None, :] < f[:, None]) | ((f[None, :] == f[:, None]) & (idx[None, :] < idx[:, None]))
    winner = valid & ~jnp.any(beaten, axis=1)
    existing = st.table[keys]
    ex = jnp.clip(existing, 0)
    is_new = winner & (existing < 0)
    is_upd = winner & (existing >= 0) & (st.state[ex] == _OPEN) & (g < st.g[ex])
    slot = st.count + jnp.cumsum(is_new) - 1
    n_new = jnp.sum(is_new)
    overflow = st.count + n_new > cfg.capacity
    cap = cfg.capacity
    target = jnp.where(is_new & ~overflow, slot, jnp.where(is_upd, ex, cap))

    def put(arr, val):
        return arr.at[target].set(val, mode="drop")

    table = st.table.at[jnp.where(is_new & ~overflow, keys, st.table.shape[0])].set(slot.astype(jnp.int32), mode="drop")
    return st.replace(
        pos=put(st.pos, child_p),
        vel=put(st.vel, child_v),
        time=put(st.time, jnp.full(n_in, st.time[cur] + cfg.tau)),
        g=put(st.g, g),
        f=put(st.f, f),
        parent=put(st.parent, jnp.full(n_in, cur, jnp.int32)),
        state=put(st.state, jnp.full(n_in, _OPEN, jnp.int8)),
        air=put(st.air, air),
        table=table,
        count=jnp.where(overflow, st.count, st.count + n_new),
        status=jnp.where(overflow, NO_PATH, st.status),
    )


def _search_step(m, cfg, goal, goal_vel, movers, st: _Search) -> _Search:
    open_f = jnp.where(st.state == _OPEN, st.f, jnp.inf)
    cur = _first_argmin(open_f).astype(jnp.int32)
    has_open = open_f[cur] < jnp.inf
    p = st.pos[cur]
    near = has_open & jnp.all(jnp.abs(p - goal) <= cfg.near_end, axis=-1)
    # The shot is only tried near the goal; a single (unbatched) search then skips its cost elsewhere.
    no_shot = (jnp.array(False), jnp.float32(0.0), jnp.float32(0.0), jnp.array(False))
    def shot():
        return _try_shot(m, cfg, p, st.vel[cur], st.time[cur], goal, goal_vel, floor_height(m), movers)

    free, shot_cost, shot_t, shot_air = jax.lax.cond(near, shot, lambda: no_shot)
    stop = (near & free) | ~has_open
    # A search that ends keeps its arrays: its children are dropped rather than the whole state selected
    # (a select would copy the node pool and the voxel table every step).
    child_p, child_v, g, f, air, valid = _expand(m, cfg, goal, goal_vel, movers, st, cur)
    closed = st.replace(state=st.state.at[jnp.where(stop, st.state.shape[0], cur)].set(_CLOSED, mode="drop"),
                        expansions=st.expansions + (~stop).astype(jnp.int32))
    st = _insert_children(m, cfg, closed, cur, (child_p, child_v, g, f, air, valid & ~stop))
    return st.replace(
        status=jnp.where(stop, jnp.where(has_open, REACHED, NO_PATH), st.status).astype(jnp.int32),
        goal_node=jnp.where(stop, cur, st.goal_node),
        shot_time=jnp.where(stop, shot_t, st.shot_time),
        shot_cost=jnp.where(stop, shot_cost, st.shot_cost),
        shot_air=jnp.where(stop, shot_air, st.shot_air),
    )


def _initial_search(m, cfg, start_p, start_v, goal, goal_vel) -> _Search:
    cap = cfg.capacity
    dims, _ = _hash_geometry(m, cfg)
    h0, _ = obvp_heuristic(goal - start_p, start_v, goal_vel, cfg)
    zeros3 = jnp.zeros((cap, 3), jnp.float32)
    table = jnp.full(int(np.prod(dims)), -1, jnp.int32).at[_key(m, cfg, start_p)].set(0)
    return _Search(
        pos=zeros3.at[0].set(start_p),
        vel=zeros3.at[0].set(start_v),
        time=jnp.zeros(cap, jnp.float32),
        g=jnp.zeros(cap, jnp.float32),
        f=jnp.full(cap, jnp.inf, jnp.float32).at[0].set(cfg.lambda_heu * cfg.tie_breaker * h0),
        parent=jnp.full(cap, -1, jnp.int32),
        state=jnp.zeros(cap, jnp.int8).at[0].set(_OPEN),
        air=jnp.zeros(cap, bool),
        table=table,
        count=jnp.int32(1),
        status=jnp.int32(RUNNING),
        goal_node=jnp.int32(0),
        shot_time=jnp.float32(0.0),
        shot_cost=jnp.float32(0.0),
        shot_air=jnp.array(False),
        expansions=jnp.int32(0),
    )


def _sample_path(m, cfg, st: _Search, goal, goal_vel):
    """Node chain goal_node -> root as a trajectory sampled at ``guide_samples`` uniform times."""
    length = cfg.path_capacity

    def walk(node, _):
        return jnp.where(node >= 0, st.parent[jnp.clip(node, 0)], -1), node

    _, chain = jax.lax.scan(walk, st.goal_node, None, length=length)  # goal_node, parent, ...
    n_nodes = jnp.sum(chain >= 0)
    too_long = st.parent[jnp.clip(chain[-1], 0)] >= 0
    order = jnp.clip(n_nodes - 1 - jnp.arange(length), 0, length - 1)  # root first
    nodes = jnp.clip(chain[order], 0)
    n_prims = n_nodes - 1
    t_nodes = n_prims * cfg.tau
    total = t_nodes + st.shot_time
    times = jnp.linspace(0.0, 1.0, cfg.guide_samples) * total
    k = jnp.clip(jnp.floor(times / cfg.tau).astype(jnp.int32), 0, jnp.maximum(n_prims - 1, 0))
    local = times - k * cfg.tau
    p0, v0, p1 = st.pos[nodes[k]], st.vel[nodes[k]], st.pos[nodes[k + 1]]
    # The input of a primitive follows from its end velocity (exact except after a landing snap).
    u = (st.vel[nodes[k + 1]] - v0) / cfg.tau
    on_prim = p0 + v0 * local[:, None] + 0.5 * u * local[:, None] ** 2
    on_prim = on_prim.at[:, 2].set(jnp.maximum(on_prim[:, 2], floor_height(m)))
    on_prim = jnp.where((local >= cfg.tau - 1e-6)[:, None], p1, on_prim)
    last = st.goal_node
    on_shot = _shot(st.pos[last], st.vel[last], goal, goal_vel, jnp.maximum(st.shot_time, 1e-3),
                    jnp.clip(times - t_nodes, 0.0))
    samples = jnp.where((times < t_nodes)[:, None], on_prim, on_shot)
    air_nodes = jnp.sum(jnp.where(jnp.arange(length) < n_nodes - 1, st.air[chain], False)) * cfg.tau
    air_time = air_nodes + st.shot_air * st.shot_time
    return samples, total, air_time, too_long


@flax.struct.dataclass
class SearchInput:
    """One search's inputs: the map, the start (3,) m and (3,) m/s, the goal (3,) m, the goal velocity (3,) m/s
    and the movers (M, 5) or None (see ``kinodynamic_astar``)."""

    m: OccupancyMap
    start_pos: jax.Array
    start_vel: jax.Array
    goal: jax.Array
    goal_vel: jax.Array
    movers: jax.Array | None


def search_input(m: OccupancyMap, start_pos, start_vel, goal, movers=None, goal_vel=None) -> SearchInput:
    """The search's inputs (goal_vel None: at rest)."""
    return SearchInput(m=m, start_pos=start_pos, start_vel=start_vel, goal=goal,
                       goal_vel=jnp.zeros(3, jnp.float32) if goal_vel is None else jnp.asarray(goal_vel, jnp.float32),
                       movers=movers)


def search_loop(cfg: KinoAstarConfig) -> Loop:
    """``kinodynamic_astar`` as a ``lane_pool.Loop`` over ``SearchInput`` (one expansion per step)."""

    def init(x: SearchInput) -> _Search:
        start_pos, start_vel = _snap_start(x, cfg)
        return _initial_search(x.m, cfg, start_pos, start_vel, x.goal, x.goal_vel)

    def cond(x: SearchInput, st: _Search) -> jax.Array:
        return (st.status == RUNNING) & (st.expansions < cfg.max_expansions)

    def body(x: SearchInput, st: _Search) -> _Search:
        return _search_step(x.m, cfg, x.goal, x.goal_vel, x.movers, st)

    def finish(x: SearchInput, st: _Search) -> KinoPath:
        samples, total, air_time, too_long = _sample_path(x.m, cfg, st, x.goal, x.goal_vel)
        ok = (st.status == REACHED) & ~too_long
        cost = st.g[st.goal_node] + st.shot_cost
        return KinoPath(
            status=jnp.where(ok, REACHED, NO_PATH).astype(jnp.int32),
            cost=jnp.where(ok, cost, jnp.inf),
            samples=jnp.where(ok, samples, x.goal),
            duration=jnp.where(ok, total, 0.0),
            air_time=jnp.where(ok, air_time, 0.0),
            expansions=st.expansions,
            num_nodes=st.count,
        )

    return Loop(init=init, cond=cond, body=body, finish=finish)


def _snap_start(x: SearchInput, cfg: KinoAstarConfig):
    on_ground = x.start_pos[2] - floor_height(x.m) <= cfg.ground_judge
    return (x.start_pos.at[2].set(jnp.where(on_ground, floor_height(x.m), x.start_pos[2])),
            x.start_vel.at[2].set(jnp.where(on_ground, 0.0, x.start_vel[2])))


def kinodynamic_astar(m: OccupancyMap, start_pos, start_vel, goal, cfg: KinoAstarConfig,
                      movers: jax.Array | None = None, goal_vel: jax.Array | None = None) -> KinoPath:
    """Search from (start_pos (3,) m, start_vel (3,) m/s) to goal (3,) m, arriving at ``goal_vel`` (3,) m/s
    (None: at rest; Fast-Planner's end_vel, which the shot and the heuristic aim at). jit/vmap-able.

    A start within ground_judge of the floor is snapped onto it with v_z = 0. ``movers`` (M, 5) or None: moving
    obstacles at the start time (:mod:`omega_jax.planning.movers`), avoided in time.
    """
    return run(search_loop(cfg), search_input(m, start_pos, start_vel, goal, movers, goal_vel))
