"""The B-spline optimiser's collision check (the L-BFGS optimisation itself runs in every planner test), and the
fixed-work back end against the default."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agreement import assert_plans_agree
from omega_jax.experiments.problems import random_problems
from omega_jax.planning.bspline_optimizer import (
    FixedWork,
    OptimizerConfig,
    OptInput,
    Problem,
    check_trajectory,
    optimizer_loop,
)
from omega_jax.planning.inflated_map import OccupancyMap
from omega_jax.planning.lane_pool import run
from omega_jax.planning.planner import PlannerConfig, pair_term, plan

N = 12
MASK = jnp.arange(N) < 10


def _line():
    """A straight curve along x from 0.2 to 3.8 m at y = z = 1 m: 10 valid control points, dt 0.5 s (3.5 s)."""
    x = np.concatenate([[0.2, 0.2], np.linspace(0.2, 3.8, 6), [3.8, 3.8], [3.8, 3.8]])
    return jnp.asarray(np.stack([x, np.ones(N), np.ones(N)], 1), jnp.float32), jnp.float32(0.5)


def _map(*blocked_x):
    """A 4 x 2 x 2 m grid of 0.1 m voxels, the voxel columns at the given x (m) occupied on the line y = z = 1."""
    occupied = np.zeros((40, 20, 20), bool)
    for x in blocked_x:
        occupied[int(x / 0.1), 10, 10] = True
    return OccupancyMap(jnp.asarray(occupied), jnp.zeros(3, jnp.float32), jnp.float32(0.1))


def test_check_trajectory_reports_hits_early_hits_and_only_the_checked_fraction():
    q, dt = _line()
    assert [bool(v) for v in check_trajectory(_map(), q, MASK, dt, 256)] == [False, False]
    assert [bool(v) for v in check_trajectory(_map(3.0), q, MASK, dt, 256)] == [True, False]
    assert [bool(v) for v in check_trajectory(_map(0.25), q, MASK, dt, 256)] == [True, True]
    # 3.0 m is reached late: the first 2/3 of the duration stay short of it
    assert [bool(v) for v in check_trajectory(_map(3.0), q, MASK, dt, 256, 2.0 / 3.0)] == [False, False]


def test_check_trajectory_samples_movers_in_time():
    q, dt = _line()
    # A mover standing on the curve's end, and one that crosses the start before the robot gets there.
    standing = jnp.array([[3.8, 1.0, 0.0, 0.0, 0.3]])
    assert [bool(v) for v in check_trajectory(_map(), q, MASK, dt, 256, movers=standing)] == [True, False]
    gone = jnp.array([[1.5, 1.0, 0.0, 5.0, 0.3]])  # at x = 1.5 m at t = 0, leaving along y at 5 m/s
    assert [bool(v) for v in check_trajectory(_map(), q, MASK, dt, 256, movers=gone)] == [False, False]


# ----------------------------------------------------------------------------------------------
# The fixed-work back end (OptimizerConfig.back_end = "fixed")
# ----------------------------------------------------------------------------------------------

FIXED = PlannerConfig(solver=OptimizerConfig(back_end="fixed"))
# The default stops at |g| < 1e-3 max(1, |x|), which leaves weakly curved directions of the jerk cost up to
# decimetres short of the minimum; this one runs far closer to it (the reference the fixed back end is held to).
CONVERGED = PlannerConfig(solver=OptimizerConfig(g_epsilon=1e-5, max_iterations=1000, max_total_iterations=3000))


def _plan_fn(cfg):
    return lambda occ, start, goal: plan(occ, jnp.zeros(3), 0.1, start, jnp.zeros(3), jnp.zeros(3), goal, cfg)


@pytest.fixture(scope="module")
def problems():
    return random_problems(seed=7, count=12)


@pytest.fixture(scope="module")
def fixed_single():
    return jax.jit(_plan_fn(FIXED))


def _each(fn, problems, n):
    return [jax.device_get(fn(problems.occupancy[i], problems.start[i], problems.goal[i])) for i in range(n)]


def test_fixed_back_end_matches_the_default_on_easy_problems(problems, fixed_single):
    default = _each(jax.jit(_plan_fn(PlannerConfig())), problems, 12)
    converged = _each(jax.jit(_plan_fn(CONVERGED)), problems, 12)
    fixed = _each(fixed_single, problems, 12)
    easy = [i for i, d in enumerate(default) if bool(d.success) and int(d.rebounds) == 0 and int(d.restarts) == 0]
    assert len(easy) >= 8
    for i in easy:
        d, c, f = default[i], converged[i], fixed[i]
        assert bool(f.success) and int(f.mask.sum()) == int(d.mask.sum()) and float(f.dt) == pytest.approx(float(d.dt))
        # Against the default: as cheap or cheaper (it stops short of the minimum), within 15 %; the curve within
        # the default's own distance to the minimum plus 5 cm.
        assert float(f.cost) <= 1.01 * float(d.cost) and float(f.cost) >= 0.85 * float(d.cost)
        short = np.max(np.abs(c.control_points - d.control_points))
        assert np.max(np.abs(f.control_points - d.control_points)) <= short + 0.05
        # Against the converged default: the same minimum, cost within 0.5 %, control points within 1 cm (an easy
        # plan's verdict comes after its first round: ``FixedWork.steps`` Newton steps, 6 by default).
        assert float(f.cost) == pytest.approx(float(c.cost), rel=0.005)
        np.testing.assert_allclose(f.control_points, c.control_points, atol=0.01)


@pytest.mark.cross_program
def test_fixed_back_end_under_vmap_equals_single_calls(problems, fixed_single):
    n = 6
    batched = jax.device_get(jax.jit(jax.vmap(_plan_fn(FIXED)))(problems.occupancy[:n], problems.start[:n], problems.goal[:n]))
    single = jax.tree.map(lambda *a: np.stack(a), *_each(fixed_single, problems, n))
    assert_plans_agree(batched, single, max_differing=0, keys=("status", "mask", "rebounds", "restarts"), atol=1e-3,
                       rtol_cost=1e-3, atol_cost=1e-5)


def _line_input(cfg: PlannerConfig, wall: bool) -> tuple:
    """(term, OptInput): the straight curve of ``_line`` as the back end's problem (rows 3..6 free), on the empty
    grid or with a wall across it at x = 2 m (the {p, v} pairs from the initial polygon)."""
    q, dt = _line()
    occupied = np.zeros((40, 20, 20), bool)
    if wall:
        occupied[19:21, 5:15, 5:15] = True
    m = OccupancyMap(jnp.asarray(occupied), jnp.zeros(3, jnp.float32), jnp.float32(0.1))
    rows = (jnp.arange(N) >= 3) & (jnp.arange(N) <= 6)
    term = pair_term(cfg)
    data, _, ground = term.initial(m, q, rows, jnp.zeros(N, bool), q[:10])
    problem = Problem(base=q, free=rows, mask=MASK, dt=dt, goal=q[9], z_ground=jnp.float32(0.0), reference=q)
    return term, OptInput(jax.tree.map(lambda a: a[0], data), m, problem, ground, jnp.zeros(3), jnp.zeros(3))


def test_fixed_back_end_has_no_while_loop_and_does_its_set_work():
    schedule = FixedWork(rounds=2, steps=3, refine_steps=1)
    cfg = PlannerConfig(solver=OptimizerConfig(back_end="fixed", fixed=schedule))
    term, x = _line_input(cfg, wall=True)
    fixed_run = lambda x: run(optimizer_loop(term, cfg.optimizer), x)
    assert "while[" not in str(jax.make_jaxpr(fixed_run)(x))
    # The default's jaxpr has its while loops (the test sees them where they are).
    assert "while[" in str(jax.make_jaxpr(lambda x: run(optimizer_loop(term, PlannerConfig().optimizer), x))(x))
    result = jax.jit(fixed_run)(x)
    assert int(result.iterations) == 2 * 3 + 1


def test_fixed_back_end_flags_failures_and_never_returns_nan():
    # Too little work to clear the wall, and no damping (singular Hessians on the flat directions).
    schedule = FixedWork(rounds=1, steps=1, refine_steps=0, damping=0.0)
    cfg = PlannerConfig(solver=OptimizerConfig(back_end="fixed", fixed=schedule))
    for wall in (False, True):
        term, x = _line_input(cfg, wall)
        result = jax.jit(lambda x: run(optimizer_loop(term, cfg.optimizer), x))(x)
        for leaf in jax.tree.leaves(result):
            if jnp.issubdtype(leaf.dtype, jnp.floating):
                assert np.all(np.isfinite(np.asarray(leaf)))
        assert bool(result.success) == (not wall)
        assert bool(result.collision_free) == (not wall)


def test_an_unknown_back_end_is_refused():
    with pytest.raises(ValueError, match="back_end"):
        optimizer_loop(pair_term(PlannerConfig()), OptimizerConfig(back_end="newton"))


def test_the_banded_hessian_gives_the_dense_hessians_result():
    results = []
    for band in (3, None):
        schedule = FixedWork(rounds=3, steps=4, refine_steps=2, hessian_band=band)
        cfg = PlannerConfig(solver=OptimizerConfig(back_end="fixed", fixed=schedule))
        term, x = _line_input(cfg, wall=True)
        results.append(jax.device_get(jax.jit(lambda x: run(optimizer_loop(term, cfg.optimizer), x))(x)))
    banded, dense = results
    assert bool(banded.success) == bool(dense.success) and int(banded.rebounds) == int(dense.rebounds)
    np.testing.assert_allclose(banded.control_points, dense.control_points, atol=1e-4)
