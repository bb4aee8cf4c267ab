"""Sweeps (experiments.sweep): field paths, values and grids parsed with errors naming the argument; a batched,
padded, pooled sweep's measures equal each problem planned alone by ``planner.plan`` and measured one by one."""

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


def test_paths_values_and_grids():
    cfg = PlannerConfig()
    assert sweep.with_value(cfg, "optimizer.lambda_smooth", "2").solver.lambda_smooth == 2.0
    assert sweep.with_value(cfg, "search.w_time", 5).astar.w_time == 5.0
    assert sweep.with_value(cfg, "topo_segments", "2").topo_segments == 2
    assert sweep.with_value(cfg, "retry_other_init", "false").retry_other_init is False
    assert sweep.config_value(cfg, "solver.lambda_collision") == cfg.solver.lambda_collision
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


def test_batched_sweep_equals_plans_one_by_one():
    problems = random_problems(7, 4)  # 4 problems in chunks of 3: the last chunk is padded
    cfg = PlannerConfig()
    got, seconds, compile_s = sweep.run_planner("agr", problems, cfg, batch=BATCH, pool_size=POOL)
    assert seconds > 0 and compile_s > 0
    single = jax.jit(lambda o, org, r, s, g: plan(o, org, r, s, jnp.zeros(3), jnp.zeros(3), g, cfg))
    measure = jax.jit(plan_metrics)
    for i in range(len(problems)):
        args = (problems.occupancy[i], np.float32(problems.origin[i]), np.float32(problems.resolution[i]))
        result = single(*args, np.float32(problems.start[i]), np.float32(problems.goal[i]))
        want = measure(result, distance_field(*args), *args[1:])
        for name in ("success", "status", "energy", "duration", "smoothness", "clearance", "air_time", "iterations"):
            # the sweep keeps the distance fields in float16 (1e-3 m at 1 m)
            tol = 1e-3 if name == "clearance" else 1e-5
            np.testing.assert_allclose(getattr(got, name)[i], np.asarray(getattr(want, name)), rtol=tol, atol=tol,
                                       err_msg=f"problem {i}: {name}")
    assert np.asarray(got.success).any()
