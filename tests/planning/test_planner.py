"""AGR-Planner end to end: safety, limits, energy preference, failure codes, vmap = loop, ESDF baseline."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agreement import assert_plans_agree, differing
from omega_jax.experiments.problems import random_problems
from omega_jax.geometry.bspline import evaluate_bspline
from omega_jax.planning.inflated_map import make_map
from omega_jax.planning.planner import (
    GOAL_IN_OBSTACLE,
    NO_PATH,
    NOT_CONVERGED,
    OFF_MAP,
    OK,
    START_IN_OBSTACLE,
    PlannerConfig,
    plan,
    plan_batch,
)
from omega_jax.planning.planner_esdf import esdf, plan_esdf, plan_esdf_batch

CFG = PlannerConfig(topo_segments=1)
ZERO = jnp.zeros(3)


def _plan_fn(planner, cfg=CFG):
    return lambda occ, origin, res, start, goal: planner(occ, origin, res, start, ZERO, ZERO, goal, cfg)


@pytest.fixture(scope="module")
def single():
    return jax.jit(_plan_fn(plan))


@pytest.fixture(scope="module")
def default_single():
    return jax.jit(_plan_fn(plan, PlannerConfig()))


@pytest.fixture(scope="module")
def no_retry():
    return jax.jit(_plan_fn(plan, PlannerConfig(retry_other_init=False)))


def _args(problems, b=slice(None)):
    """Planner arguments of problem b (all of them by default, for vmap)."""
    return (problems.occupancy[b], problems.origin[b].astype(np.float32), np.float32(problems.resolution[b]),
            problems.start[b].astype(np.float32), problems.goal[b].astype(np.float32))


@pytest.fixture(scope="module")
def problems():
    return random_problems(seed=1, count=6)


@pytest.fixture(scope="module")
def batched(problems):
    fn = jax.jit(jax.vmap(_plan_fn(plan)))
    return fn(*_args(problems))


def _sample_every_cm(r):
    n = int(r.mask.sum())
    duration = (n - 3) * float(r.dt)
    t = np.linspace(0.0, duration, 2000)
    _, vel, _ = evaluate_bspline(r.control_points, r.mask, r.dt, jnp.asarray(t, jnp.float32))
    speed = float(np.max(np.linalg.norm(vel, axis=-1)))
    t = np.linspace(0.0, duration, int(np.ceil(duration * speed / 0.01)) + 2)
    return evaluate_bspline(r.control_points, r.mask, r.dt, jnp.asarray(t, jnp.float32))


def _inflated_occupied(occ, points):
    m = make_map(occ, ZERO, 0.1, CFG.robot_radius, CFG.max_inflation_voxels)
    grid = np.asarray(m.occupied)
    idx = np.floor(np.asarray(points) / 0.1).astype(int)
    inside = np.all((idx >= 0) & (idx < grid.shape), axis=-1)
    idx = np.clip(idx, 0, np.array(grid.shape) - 1)
    return ~inside | grid[idx[:, 0], idx[:, 1], idx[:, 2]]


def test_successful_plans_are_safe_and_within_limits(problems, batched):
    successes = 0
    for b in range(len(problems.start)):
        r = jax.tree.map(lambda a: a[b], batched)
        if not bool(r.success):
            continue
        successes += 1
        pos, vel, acc = _sample_every_cm(r)
        assert not np.any(_inflated_occupied(problems.occupancy[b], pos))
        assert np.max(np.abs(vel)) <= CFG.v_max * 1.05
        assert np.max(np.abs(acc)) <= CFG.a_max * 1.05
        q = np.asarray(r.control_points)[: int(r.mask.sum())]
        ground = q[:, 2] - 0.05 <= CFG.ground_judge
        a, c = q[1:-1, :2] - q[:-2, :2], q[2:, :2] - q[1:-1, :2]
        la, lc = np.linalg.norm(a, axis=1), np.linalg.norm(c, axis=1)
        cos = np.clip(np.sum(a * c, 1) / np.maximum(la * lc, 1e-12), -1.0, 1.0)
        kappa = np.where(la * lc > 1e-6, np.arccos(cos), 0.0) / (0.5 * (la + lc) + 1e-9)
        triples = ground[:-2] & ground[1:-1] & ground[2:]
        assert np.all(kappa[triples] <= CFG.kappa_max * 1.05 + 1e-3)
        np.testing.assert_allclose(pos[-1], problems.goal[b], atol=CFG.solver.goal_tolerance)
    assert successes >= 3


@pytest.mark.cross_program
def test_vmap_equals_loop(problems, batched, single):
    _assert_batch_matches_loop(problems, batched, single)


@pytest.fixture(scope="module")
def default_batched(problems):
    return jax.jit(jax.vmap(_plan_fn(plan, PlannerConfig())))(*_args(problems))


@pytest.mark.cross_program
def test_vmap_equals_loop_one_candidate(problems, default_batched, default_single):
    # The default single candidate runs unbatched inside ``plan``; under an outer vmap it is batched again.
    _assert_batch_matches_loop(problems, default_batched, default_single)


@pytest.mark.cross_program
def test_plan_batch_equals_vmap_of_its_pool_width(problems, default_batched):
    # The problems twice through a pool as wide as the vmap: the second six refill lanes that ended, the retry
    # pass takes only the failed plans, and one lane is harvested per step. Each lane does the vmap's arithmetic
    # at the same width, but in another compiled program (tests/agreement.py): the plans agree as two programs can.
    n = len(problems.start)
    args = [np.concatenate([a, a]) for a in _args(problems)]
    zero = np.zeros((2 * n, 3), np.float32)
    pooled = jax.jit(lambda occ, org, res, s, g: plan_batch(occ, org, res, s, zero, zero, g, PlannerConfig(), pool_size=n,
                                                           harvest=1))(*args)
    assert np.any(np.asarray(default_batched.status) == NOT_CONVERGED)  # the retry pass has work
    for half in (slice(0, n), slice(n, 2 * n)):
        assert_plans_agree(jax.tree.map(lambda a: a[half], pooled), default_batched)
    # Within the pooled program the two copies of each problem are planned alike, whichever lane took them.
    jax.tree.map(np.testing.assert_array_equal, jax.tree.map(lambda a: a[:n], pooled),
                 jax.tree.map(lambda a: a[n:], pooled))


@pytest.mark.cross_program
def test_esdf_plan_batch_plans_only_the_active_problems(problems):
    # The ESDF baseline through the pools: the active plans agree with the vmap's (same width, another program),
    # the others are zeros; the active ones are moved to the front lanes and back; harvests wait for two ended lanes.
    n = len(problems.start)
    active = np.arange(n) % 2 == 1
    zero = np.zeros((n, 3), np.float32)
    batched = jax.jit(jax.vmap(_plan_fn(plan_esdf, PlannerConfig())))(*_args(problems))
    pooled = jax.jit(lambda occ, org, res, s, g: plan_esdf_batch(occ, org, res, s, zero, zero, g, PlannerConfig(),
                                                                pool_size=n, active=active, harvest_when=2))(
        *_args(problems))
    assert np.any(np.asarray(batched.status)[active] == OK)
    assert_plans_agree(jax.tree.map(lambda a: a[active], pooled), jax.tree.map(lambda a: a[active], batched))
    for a in jax.tree.leaves(pooled):
        np.testing.assert_array_equal(a[~active], np.zeros_like(a[~active]))


@pytest.mark.cross_program
def test_failed_plan_is_retried_from_the_guide_path(default_single, no_retry):
    # Among 30 benchmark problems, those whose min-jerk initial curve ends in collision after every restart (problem
    # 29 on the machines measured; which ones is found here, since it turns on rounding) are retried from the
    # search's path: the retry is the guide-initialised plan (another program: within the planner's cross-program
    # tolerance) and counts both attempts' iterations.
    problems = random_problems(seed=0, count=30)
    from_guide_fn = jax.jit(_plan_fn(plan, PlannerConfig(init_from_guide=True)))
    plain = [no_retry(*_args(problems, b)) for b in range(30)]  # each problem planned once, without the retry
    failed = [b for b in range(30) if int(plain[b].status) == NOT_CONVERGED]
    assert failed, "no benchmark problem needs the retry"
    rescued = 0
    for b in failed:
        args = _args(problems, b)
        first, retried, from_guide = plain[b], default_single(*args), from_guide_fn(*args)
        if int(retried.status) == OK and int(from_guide.status) == OK:
            rescued += 1
            both = int(first.iterations) + int(from_guide.iterations)
            assert abs(int(retried.iterations) - both) <= max(2, both // 4), (int(retried.iterations), both)
            np.testing.assert_allclose(retried.control_points, from_guide.control_points, atol=0.2)
            pos, _, _ = _sample_every_cm(retried)
            assert not _inflated_occupied(problems.occupancy[b], pos).any()
    assert rescued >= 1
    # A plan that succeeds at once is not retried: its iterations are the first attempt's alone (a retry would add
    # a second attempt's), its curve that attempt's.
    ok = next(b for b in range(30) if int(plain[b].status) == OK)
    once = default_single(*_args(problems, ok))
    assert int(once.status) == OK
    assert abs(int(once.iterations) - int(plain[ok].iterations)) <= max(2, int(plain[ok].iterations) // 4)
    np.testing.assert_allclose(once.control_points, plain[ok].control_points, atol=0.2)


def _assert_batch_matches_loop(problems, batched, single):
    # One program per problem against one vmapped program (tests/agreement.py): the same statuses and search paths
    # on all problems but at most one. The solver stops at |g| < eps max(1, |x|): converged curves can drift along
    # the cost's flat directions (up to 0.15 m and 0.011 in cost, 7 %, measured since the exact-boundary fit), so
    # curves are compared at 0.2 m and costs at 10 % / 0.02. A plan that did not converge stops at the iteration cap
    # wherever L-BFGS happens to be, so its curve is compared for sanity only.
    loop = jax.tree.map(lambda *xs: np.stack(xs), *[single(*_args(problems, b)) for b in range(len(problems.start))])
    agree = assert_plans_agree(loop, batched)
    search = differing(loop.search, batched.search, ("samples", "cost"))
    assert search.sum() <= 1, f"search paths differ on problems {np.flatnonzero(search)}"
    assert agree.sum() >= len(agree) - 1 and np.isfinite(np.asarray(batched.control_points)).all()


@pytest.mark.cross_program
def test_iteration_budget_bounds_a_plan_and_leaves_shorter_ones_alone(problems, no_retry):
    # The budget bounds one optimisation; a retried plan gets a second one (see the retry test). The capped planner
    # is another program: plans that need fewer iterations than the cap agree with the uncapped ones as two
    # programs can (tests/agreement.py), all but at most one of them exactly in status and iterations.
    cap = 30
    base = PlannerConfig(retry_other_init=False)
    capped = jax.jit(_plan_fn(plan, dataclasses.replace(base, solver=dataclasses.replace(base.solver, max_total_iterations=cap))))
    longer, differ = 0, 0
    for b in range(len(problems.start)):
        args = _args(problems, b)
        r, rc = no_retry(*args), capped(*args)
        assert int(rc.iterations) <= cap and np.isfinite(np.asarray(rc.control_points)).all()
        if int(r.iterations) <= cap:
            if int(rc.iterations) == int(r.iterations) and int(rc.status) == int(r.status):
                np.testing.assert_allclose(rc.control_points, r.control_points, atol=0.2)
            else:
                differ += 1
        else:
            longer += 1
            assert int(rc.iterations) == cap
    assert 0 < longer < len(problems.start) and differ <= 1


def _wall_map(gap_start):
    occ = np.zeros((64, 64, 16), bool)
    occ[30:33, :, :5] = True  # a 0.5 m wall across the map, low enough to fly over
    occ[30:33, gap_start : gap_start + 8, :] = False  # one 0.8 m opening
    return occ


def test_energy_preference_ground_detour_vs_flight(single):
    start, goal = np.array([0.5, 1.0, 0.05], np.float32), np.array([5.9, 1.0, 0.05], np.float32)
    near = single(_wall_map(14), ZERO, np.float32(0.1), start, goal)
    far = single(_wall_map(52), ZERO, np.float32(0.1), start, goal)
    assert bool(near.success) and not np.any(np.asarray(near.air)) and float(near.search.air_time) == 0.0
    assert float(far.search.air_time) > 0.0
    assert bool(far.success) and np.any(np.asarray(far.air))


def test_plan_keeps_clear_of_a_crossing_mover():
    """A mover that crosses the straight plan where the robot would be: the mover-blind plan meets it, the plan
    that is given its prediction succeeds and keeps clear of it at every time (dense samples)."""
    occ = np.zeros((64, 64, 16), bool)
    start, goal = np.array([0.5, 3.2, 0.05], np.float32), np.array([5.9, 3.2, 0.05], np.float32)
    run = jax.jit(lambda movers: plan(occ, ZERO, 0.1, start, ZERO, ZERO, goal, CFG, movers))
    blind = run(np.zeros((1, 5), np.float32))  # a mover of radius 0 at the origin: harmless
    assert bool(blind.success)
    t_meet = 2.0
    (meet,), _, _ = evaluate_bspline(blind.control_points, blind.mask, blind.dt, jnp.array([t_meet]))
    radius = 0.65
    mover = np.array([[meet[0], meet[1] - 1.5 * t_meet / 2, 0.0, 0.75, radius]], np.float32)  # at `meet` at t_meet
    aware = run(mover)
    assert bool(aware.success)
    for r, clear in ((blind, False), (aware, True)):
        pos, _, _ = _sample_every_cm(r)
        n = int(r.mask.sum())
        t = np.linspace(0.0, (n - 3) * float(r.dt), len(pos))
        at = mover[0, :2] + t[:, None] * mover[0, 2:4]
        gap = np.linalg.norm(np.asarray(pos)[:, :2] - at, axis=1) - radius
        assert (gap.min() > 0) == clear, gap.min()


@pytest.mark.parametrize("init_from_guide", [False, True])
def test_goal_velocity_is_the_curve_end_velocity(init_from_guide):
    """A goal to arrive at moving (the loop's local target): the plan succeeds, stays clear of the inflated map,
    ends at the goal with that velocity; from the search's path (which aims at it) it takes less time than the
    plan that ends at rest there (EGO's minimum-jerk curve keeps the rest-to-rest duration)."""
    cfg = dataclasses.replace(CFG, init_from_guide=init_from_guide)
    start, goal = np.array([0.5, 1.0, 0.05], np.float32), np.array([5.9, 1.0, 0.05], np.float32)
    v1 = np.array([1.2, 0.3, 0.0], np.float32)
    run = jax.jit(lambda gv: plan(_wall_map(14), ZERO, 0.1, start, ZERO, ZERO, goal, cfg, goal_vel=gv))
    moving, at_rest = run(v1), run(np.zeros(3, np.float32))
    assert bool(moving.success) and bool(at_rest.success)
    pos, _, _ = _sample_every_cm(moving)
    assert not np.any(_inflated_occupied(_wall_map(14), pos))
    end = (int(moving.mask.sum()) - 3) * float(moving.dt)
    p_end, v_end, _ = evaluate_bspline(moving.control_points, moving.mask, moving.dt, jnp.float32(end))
    np.testing.assert_allclose(np.asarray(p_end), goal, atol=CFG.solver.goal_tolerance)
    np.testing.assert_allclose(np.asarray(v_end), v1, atol=1e-3)
    if init_from_guide:
        assert float(moving.duration) < float(at_rest.duration)


def test_failures_give_status_and_no_nan(single):
    sealed = _wall_map(14)
    sealed[30:33] = True  # the wall to the map's top, no opening: the far side is out of reach (off-map is occupied)
    res = np.float32(0.1)
    cases = [
        (_wall_map(14), np.array([3.1, 0.5, 0.05]), np.array([5.9, 1.0, 0.05]), START_IN_OBSTACLE),
        (_wall_map(14), np.array([0.5, 1.0, 0.05]), np.array([3.1, 0.5, 0.05]), GOAL_IN_OBSTACLE),
        (_wall_map(14), np.array([0.5, 1.0, 0.05]), np.array([9.0, 1.0, 0.05]), OFF_MAP),
        (_wall_map(14), np.array([-2.0, 1.0, 0.05]), np.array([5.9, 1.0, 0.05]), OFF_MAP),
        (sealed, np.array([0.5, 1.0, 0.05]), np.array([5.9, 1.0, 0.05]), NO_PATH),
    ]
    for occ, start, goal, code in cases:
        r = single(occ, ZERO, res, start.astype(np.float32), goal.astype(np.float32))
        assert int(r.status) == code and not bool(r.success)
        for leaf in jax.tree.leaves(r):
            if jnp.issubdtype(leaf.dtype, jnp.floating):
                assert not np.any(np.isnan(np.asarray(leaf)))


def test_esdf_matches_brute_force():
    rng = np.random.default_rng(0)
    occ = rng.uniform(size=(10, 8, 6)) < 0.08
    m = make_map(occ, ZERO, 0.1, 0.0, 1)
    d = np.asarray(esdf(m))
    cells = np.argwhere(np.ones(occ.shape, bool))
    occupied, free = np.argwhere(occ), np.argwhere(~occ)
    pos = np.sqrt(((cells[:, None] - occupied[None]) ** 2).sum(-1).min(1))
    neg = np.sqrt(((cells[:, None] - free[None]) ** 2).sum(-1).min(1))
    ref = 0.1 * np.where(neg > 0, pos - neg + 1.0, pos)
    np.testing.assert_allclose(d.reshape(-1), ref, atol=1e-5)


def test_esdf_planner_same_api():
    fn = jax.jit(_plan_fn(plan_esdf))
    start, goal = np.array([0.5, 1.0, 0.05], np.float32), np.array([5.9, 1.0, 0.05], np.float32)
    r = fn(_wall_map(14), ZERO, np.float32(0.1), start, goal)
    assert int(r.search.status) == 1 and r.control_points.shape == (CFG.num_ctrl, 3)
    assert int(r.status) in (OK, 4)
    for leaf in jax.tree.leaves(r):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert not np.any(np.isnan(np.asarray(leaf)))
    if bool(r.success):
        pos, _, _ = _sample_every_cm(r)
        assert not np.any(_inflated_occupied(_wall_map(14), pos))
