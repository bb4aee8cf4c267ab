"""Sweeps (experiments.sweep): sweep arguments and grids parsed with errors naming the argument (the paths
themselves: tests/planning/test_config_paths.py); a sweep of
single plans equals ``planner.plan`` and the measures computed one by one; a batched, padded, pooled sweep equals
``vmap(plan)`` of its chunks, measured one by one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.experiments import sweep
from omega_jax.experiments.metrics import distance_field, plan_metrics
from omega_jax.experiments.problems import random_problems
from omega_jax.planning.planner import PlannerConfig, plan

# The sizes the CLI test uses too (one compiled program for both).
BATCH, POOL = 3, 2


def test_sweep_arguments_and_grids():
    assert sweep.parse_sweep("clearance=0.2, 0.3") == ("clearance", (0.2, 0.3))
    points = sweep.grid(["optimizer.lambda_smooth=0.5,1", "clearance=0.2,0.3,0.4"])
    assert len(points) == 6 and points[1] == {"optimizer.lambda_smooth": 0.5, "clearance": 0.3}
    assert sweep.grid([]) == [{}]


@pytest.mark.parametrize("spec, message", [
    ("optimizer.lambda_smoth=1,2", "solver has no field 'lambda_smoth'"),
    ("nonsense=1", "PlannerConfig has no field 'nonsense'"),
    ("solver.v_max=1,2", "set the robot limit v_max at the top level"),
    ("solver=1", "names a group of fields"),
    ("clearance=a,b", "clearance='a': not a float"),
    ("retry_other_init=maybe", "not a bool"),
    ("clearance", "expected PATH=V1,V2"),
    ("clearance=0.2,0.2", "repeated values"),
])
def test_bad_sweep_arguments_name_themselves(spec, message):
    with pytest.raises(ValueError, match=message):
        sweep.grid([spec])


def test_a_field_swept_twice_and_an_unknown_planner_are_refused():
    with pytest.raises(ValueError, match="swept twice"):
        sweep.grid(["clearance=0.2", "clearance=0.3"])
    with pytest.raises(ValueError, match="--planners 'rrt'"):
        sweep.run_planner("rrt", random_problems(0, 1), PlannerConfig())


def _check(got, wants, max_differing=1):
    """The sweep's measures ``got`` of problems 0..n-1 against ``wants`` (the reference's, one per problem) from
    another compiled program (tests/agreement.py): at most ``max_differing`` problems differ in a discrete result
    (success, status, iterations); the measures of the others agree within the tolerances below."""
    differ = [i for i, want in enumerate(wants)
              if any(int(getattr(got, name)[i]) != int(getattr(want, name)) for name in ("success", "status", "iterations"))]
    assert len(differ) <= max_differing, f"problems {differ} differ in success, status or iterations"
    for i, want in enumerate(wants):
        if i in differ:
            continue
        for name in ("energy", "duration", "smoothness", "clearance", "air_time"):
            # The sweep keeps the distance fields in float16 (1e-3 m at 1 m); the jerk's third differences of the
            # control points cancel about three digits of rounding.
            tol = 1e-3 if name in ("clearance", "smoothness") else 1e-5
            np.testing.assert_allclose(getattr(got, name)[i], np.asarray(getattr(want, name)), rtol=tol, atol=tol,
                                       err_msg=f"problem {i}: {name}")


def _args(problems, i):
    return (problems.occupancy[i], np.float32(problems.origin[i]), np.float32(problems.resolution[i]),
            np.float32(problems.start[i]), np.float32(problems.goal[i]))


def _reference(result, problems, i):
    occ, origin, res = _args(problems, i)[:3]
    return jax.jit(plan_metrics)(result, distance_field(occ, origin, res), origin, res)


CFG = PlannerConfig()
_plan = lambda o, org, r, s, g: plan(o, org, r, s, jnp.zeros(3), jnp.zeros(3), g, CFG)


@pytest.mark.cross_program
def test_a_sweep_of_single_plans_equals_plan_one_by_one():
    problems = random_problems(7, 4)
    got, seconds, compile_s = sweep.run_planner("agr", problems, CFG, batch=0)
    assert seconds > 0 and compile_s > 0
    single = jax.jit(_plan)
    _check(got, [_reference(single(*_args(problems, i)), problems, i) for i in range(len(problems))])
    assert np.asarray(got.success).any()


@pytest.mark.cross_program
def test_a_batched_padded_pooled_sweep_equals_its_chunks_planned_by_vmap():
    """Chunks of 3 over 4 problems (the last padded with the first two), pools of 2 lanes, against ``vmap(plan)``
    of each padded chunk measured plan by plan (``plan_batch`` equals the vmap at equal width). Not against single
    plans: the batched program rounds differently, and on problem 3 the optimiser grows that into another restart
    and a curve with 6 % more jerk."""
    problems = random_problems(7, 4)
    got, _, _ = sweep.run_planner("agr", problems, CFG, batch=BATCH, pool_size=POOL)
    batched = jax.jit(jax.vmap(_plan))
    wants = []
    for lo in range(0, len(problems), BATCH):
        idx = np.arange(lo, lo + BATCH) % len(problems)
        results = batched(*(np.stack(a) for a in zip(*(_args(problems, i) for i in idx))))
        wants += [_reference(jax.tree.map(lambda a, k=k: a[k], results), problems, i)
                  for k, i in enumerate(idx[: len(problems) - lo])]
    _check(got, wants)


def test_distance_fields_are_each_problems_field_in_chunks():
    """``distance_fields`` over chunks (the last one short) equals ``distance_field`` of each problem alone, to
    float16 rounding."""
    problems = random_problems(3, 3)
    got = sweep.distance_fields(problems, batch=2)
    occ, origin, resolution = sweep.planner_inputs(problems)[:3]
    for i in range(3):
        want = np.asarray(distance_field(occ[i], origin[i], resolution[i]))
        np.testing.assert_allclose(got[i].astype(np.float32), want, rtol=2e-3, atol=1e-3)
    assert got.shape == (3, *want.shape) and got.dtype == np.float16
