"""Kinodynamic A*: the JAX search against a plain-Python heapq implementation of the same search."""

import dataclasses
import heapq

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.planning.inflated_map import make_map
from omega_jax.planning.kinodynamic_astar import (
    NO_PATH,
    REACHED,
    KinoAstarConfig,
    input_set,
    kinodynamic_astar,
    obvp_heuristic,
)

CFG = KinoAstarConfig(capacity=1024, max_expansions=128)
SHAPE = (40, 40, 12)


def ref_obvp(dp, v0, v1, cfg):
    """Fast-Planner's closed form: real roots of the quartic dJ/dT = 0 that are >= T_bar, plus T_bar."""
    c1 = -12.0 * (v0 + v1) @ dp
    c2 = 4.0 * (v0 @ v0 + v0 @ v1 + v1 @ v1)
    c3 = 12.0 * dp @ dp
    t_bar = max(np.max(np.abs(dp)) / (0.5 * cfg.v_max), 1e-2)
    roots = np.roots([cfg.w_time, 0.0, -c2, -2.0 * c1, -3.0 * c3])
    cands = [t_bar] + [r.real for r in roots if abs(r.imag) < 1e-8 and r.real >= t_bar]
    costs = [c3 / t**3 + c1 / t**2 + c2 / t + cfg.w_time * t for t in cands]
    i = int(np.argmin(costs))
    return costs[i], cands[i]


def ref_search(occ, res, start, v_start, goal, cfg, movers=None, goal_vel=np.zeros(3)):
    """The same search as omega_jax.planning.kinodynamic_astar, written with a dict, lists and heapq (float64); movers
    (M, 5) are tested at each sample's time (node time + its offset) up to cfg.mover_time; the shot and the
    heuristic end at goal_vel (3,)."""
    floor = 0.5 * res
    dims = np.array(occ.shape)
    hdims = -(-dims // cfg.hash_stride)

    def occupied(p):
        idx = np.floor(p / res).astype(int)
        return bool(np.any(idx < 0) or np.any(idx >= dims) or occ[tuple(idx)])

    def near_mover(p, t):
        if movers is None or t > cfg.mover_time:
            return False
        at = movers[:, :2] + t * movers[:, 2:4]
        return bool(np.any(np.linalg.norm(p[:2] - at, axis=1) - movers[:, 4] < cfg.mover_margin))

    def key(p):
        i = np.clip(np.floor(p / (res * cfg.hash_stride)).astype(int), 0, hdims - 1)
        return (i[0] * hdims[1] + i[1]) * hdims[2] + i[2]

    def h(p, v):
        return cfg.lambda_heu * cfg.tie_breaker * ref_obvp(goal - p, v, goal_vel, cfg)[0]

    start = start.copy()
    v_start = v_start.copy()
    if start[2] - floor <= cfg.ground_judge:
        start[2], v_start[2] = floor, 0.0
    nodes = [dict(p=start, v=v_start, t=0.0, g=0.0, f=h(start, v_start), state="open")]
    table = {key(start): 0}
    heap = [(nodes[0]["f"], 0)]
    inputs = input_set(cfg).astype(np.float64)
    fracs = np.arange(1, cfg.check_num + 1) / cfg.check_num * cfg.tau
    expansions = 0
    while expansions < cfg.max_expansions:
        while heap and (nodes[heap[0][1]]["state"] != "open" or heap[0][0] != nodes[heap[0][1]]["f"]):
            heapq.heappop(heap)
        if not heap:
            return NO_PATH, np.inf
        _, cur = heapq.heappop(heap)
        n = nodes[cur]
        if np.all(np.abs(n["p"] - goal) <= cfg.near_end):
            j, t = ref_obvp(goal - n["p"], n["v"], goal_vel, cfg)
            dp, dv = goal - n["p"] - n["v"] * t, goal_vel - n["v"]
            a, b = (-2.0 * dp + t * dv) / t**3, (3.0 * dp - t * dv) / t**2
            ss = np.arange(1, cfg.shot_samples + 1) * t / cfg.shot_samples
            pts = a * ss[:, None] ** 3 + b * ss[:, None] ** 2 + n["v"] * ss[:, None] + n["p"]
            pts[:, 2] = np.maximum(pts[:, 2], floor)
            if not any(occupied(q) or near_mover(q, n["t"] + sq) for q, sq in zip(pts, ss)):
                air = np.any(pts[:, 2] - floor > cfg.ground_judge)
                return REACHED, n["g"] + j + cfg.w_air * t * air + cfg.w_climb * max(goal[2] - n["p"][2], 0.0)
        n["state"] = "closed"
        expansions += 1
        on_ground = not (n["p"][2] - floor > cfg.ground_judge)
        children = []
        for i, u in enumerate(inputs):
            pts = n["p"] + n["v"] * fracs[:, None] + 0.5 * u * fracs[:, None] ** 2
            pts[:, 2] = np.maximum(pts[:, 2], floor)
            p, v = pts[-1].copy(), n["v"] + u * cfg.tau
            if p[2] - floor <= cfg.ground_judge and not on_ground:
                p[2], v[2] = floor, 0.0
            if any(occupied(q) or near_mover(q, n["t"] + fq) for q, fq in zip(pts, fracs)) or np.any(np.abs(v) > cfg.v_max + 1e-4):
                continue
            if (on_ground and u[2] < 0) or key(p) == key(n["p"]):
                continue
            air = np.any(pts[:, 2] - floor > cfg.ground_judge)
            g = n["g"] + (u @ u + cfg.w_time) * cfg.tau + cfg.w_air * cfg.tau * air + cfg.w_climb * max(p[2] - n["p"][2], 0.0)
            children.append((key(p), i, p, v, g, g + h(p, v)))
        best = {}
        for c in children:
            if c[0] not in best or c[5] < best[c[0]][5]:
                best[c[0]] = c
        winners = sorted(best.values(), key=lambda c: c[1])
        new = [c for c in winners if c[0] not in table]
        if len(nodes) + len(new) > cfg.capacity:
            return NO_PATH, np.inf
        for k, _, p, v, g, f in winners:
            e = table.get(k)
            if e is None:
                table[k] = len(nodes)
                nodes.append(dict(p=p, v=v, t=n["t"] + cfg.tau, g=g, f=f, state="open"))
                heapq.heappush(heap, (f, table[k]))
            elif nodes[e]["state"] == "open" and g < nodes[e]["g"]:
                nodes[e].update(p=p, v=v, t=n["t"] + cfg.tau, g=g, f=f)
                heapq.heappush(heap, (f, e))
    return NO_PATH, np.inf


def random_map(rng, walled=False):
    occ = np.zeros(SHAPE, bool)
    for _ in range(10):
        x, y = rng.integers(6, 34, 2)
        w, d = rng.integers(1, 4, 2)
        occ[x : x + w, y : y + d, : rng.integers(3, 12)] = True
    if walled:  # a closed full-height box around the goal
        occ[28:39, 28:39, :] = True
        occ[30:37, 30:37, :] = False
    return occ


@pytest.fixture(scope="module")
def search():
    return jax.jit(lambda m, s, v, g: kinodynamic_astar(m, s, v, g, CFG))


def _inflated(occ):
    m = make_map(occ, jnp.zeros(3), 0.1, 0.1, 1)
    return m, np.asarray(m.occupied)


def _free_ground_point(rng, occ_infl, lo, hi):
    while True:
        i, j = rng.integers(lo, hi, 2)
        if not occ_infl[i, j, 0]:
            return np.array([(i + 0.5) * 0.1, (j + 0.5) * 0.1, 0.05])


def test_heuristic_matches_closed_form():
    rng = np.random.default_rng(1)
    for _ in range(20):
        dp, v0 = rng.normal(size=3) * 2, rng.normal(size=3)
        j, t = obvp_heuristic(jnp.asarray(dp, jnp.float32), jnp.asarray(v0, jnp.float32), jnp.zeros(3), CFG)
        j_ref, _ = ref_obvp(dp, v0, np.zeros(3), CFG)
        assert j == pytest.approx(j_ref, rel=1e-4)


def test_cost_matches_reference_on_random_maps(search):
    rng = np.random.default_rng(0)
    reached = 0
    for _ in range(6):
        m, occ_infl = _inflated(random_map(rng))
        s = _free_ground_point(rng, occ_infl, 2, 8)
        g = _free_ground_point(rng, occ_infl, 30, 38)
        out = search(m, jnp.asarray(s, jnp.float32), jnp.zeros(3), jnp.asarray(g, jnp.float32))
        status, cost = ref_search(occ_infl, 0.1, s, np.zeros(3), g, CFG)
        assert int(out.status) == status
        if status == REACHED:
            reached += 1
            assert float(out.cost) == pytest.approx(cost, rel=0.01)
            assert np.all(np.isfinite(np.asarray(out.samples)))
            assert np.allclose(np.asarray(out.samples[-1]), g, atol=1e-3)
    assert reached >= 4


def test_walled_off_goal_reports_no_path(search):
    rng = np.random.default_rng(3)
    m, occ_infl = _inflated(random_map(rng, walled=True))
    s = _free_ground_point(rng, occ_infl, 2, 8)
    g = np.array([3.35, 3.35, 0.05])
    out = search(m, jnp.asarray(s, jnp.float32), jnp.zeros(3), jnp.asarray(g, jnp.float32))
    assert int(out.status) == NO_PATH
    assert ref_search(occ_infl, 0.1, s, np.zeros(3), g, CFG)[0] == NO_PATH
    assert np.all(np.isfinite(np.asarray(out.samples)))


def test_movers_match_reference_and_are_avoided_in_time():
    """Movers crossing the way between start and goal: the search with them matches the reference search's
    outcome and cost, and its path keeps mover_margin beyond every mover's radius at each sample's time (up to
    mover_time); the mover-blind search's path comes within a mover's radius."""
    occ = np.zeros(SHAPE, bool)
    m, occ_infl = _inflated(occ)
    s, g = np.array([0.55, 2.05, 0.05]), np.array([3.45, 2.05, 0.05])
    # Three movers sweeping across y = 2.05 at 0.4-0.8 m/s, reaching the straight line as the robot does.
    movers = np.array([[1.3, 0.9, 0.0, 0.8, 0.5], [2.0, 3.0, 0.0, -0.6, 0.5], [2.8, 1.0, 0.1, 0.4, 0.5]])
    cfg = dataclasses.replace(CFG, mover_time=10.0)
    run = jax.jit(lambda mv: kinodynamic_astar(m, jnp.asarray(s, jnp.float32), jnp.zeros(3), jnp.asarray(g, jnp.float32), cfg, mv))
    blind = kinodynamic_astar(m, jnp.asarray(s, jnp.float32), jnp.zeros(3), jnp.asarray(g, jnp.float32), cfg)
    out = run(jnp.asarray(movers, jnp.float32))
    status, cost = ref_search(occ_infl, 0.1, s, np.zeros(3), g, cfg, movers)
    assert int(out.status) == status == REACHED
    assert float(out.cost) == pytest.approx(cost, rel=0.01)
    assert float(out.cost) > float(blind.cost)

    def least_gap(path):
        t = np.linspace(0.0, 1.0, path.samples.shape[0]) * float(path.duration)
        at = movers[None, :, :2] + t[:, None, None] * movers[None, :, 2:4]
        return (np.linalg.norm(np.asarray(path.samples)[:, None, :2] - at, axis=-1) - movers[None, :, 4]).min()

    assert least_gap(blind) < 0.0
    # The guide samples lie between the checked ones; between checks a primitive bends by at most a few cm.
    assert least_gap(out) > cfg.mover_margin - 0.05


def test_goal_velocity_matches_reference_and_ends_moving():
    """A goal to arrive at moving (a local target's velocity): the search matches the reference search's cost,
    and its path ends at the goal with that velocity (a finite difference of the last samples)."""
    rng = np.random.default_rng(5)
    m, occ_infl = _inflated(random_map(rng))
    s = _free_ground_point(rng, occ_infl, 2, 8)
    g = _free_ground_point(rng, occ_infl, 30, 38)
    v1 = np.array([1.0, 0.5, 0.0])
    out = kinodynamic_astar(m, jnp.asarray(s, jnp.float32), jnp.zeros(3), jnp.asarray(g, jnp.float32), CFG,
                            goal_vel=jnp.asarray(v1, jnp.float32))
    status, cost = ref_search(occ_infl, 0.1, s, np.zeros(3), g, CFG, goal_vel=v1)
    assert int(out.status) == status == REACHED
    assert float(out.cost) == pytest.approx(cost, rel=0.01)
    at_rest = kinodynamic_astar(m, jnp.asarray(s, jnp.float32), jnp.zeros(3), jnp.asarray(g, jnp.float32), CFG)
    assert float(out.cost) != pytest.approx(float(at_rest.cost), rel=1e-3)
    samples = np.asarray(out.samples, np.float64)
    step = float(out.duration) / (samples.shape[0] - 1)
    np.testing.assert_allclose(samples[-1], g, atol=1e-3)
    # Second-order backward difference: exact for the shot's cubic to O(step^2).
    np.testing.assert_allclose((3 * samples[-1] - 4 * samples[-2] + samples[-3]) / (2 * step), v1, atol=0.05)
