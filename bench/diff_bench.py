"""Differentiable plans (``omega_jax.planning.differentiable``): time of one plan vs one plan + gradient.

    python bench/diff_bench.py --problems 8 --repeats 5

"plan" is ``planner.plan``; "plan + gradient" is ``jax.grad`` of a scalar of ``plan_differentiable`` (the
discrete forward, the Newton polish and the implicit backward solve) with respect to every ``PlanParams`` leaf,
both jitted, float32, from rest. Medians over ``repeats`` calls after compilation, then the median over problems.
"""

from __future__ import annotations

import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from omega_jax.experiments.problems import random_problems
from omega_jax.planning import differentiable as D
from omega_jax.planning.planner import PlannerConfig, plan


@dataclasses.dataclass(frozen=True)
class Args:
    problems: int = 8
    repeats: int = 5
    seed: int = 0
    newton_steps: int = D.SolveOptions().newton_steps


def _median(fn, args, repeats):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(args: Args):
    cfg = PlannerConfig()
    options = D.SolveOptions(newton_steps=args.newton_steps)
    zero = jnp.zeros(3, jnp.float32)
    single = jax.jit(lambda occ, org, res, s, g: plan(occ, org, res, s, zero, zero, g, cfg))

    def value(params, occ, org, res, s, g):
        sol = D.plan_differentiable(occ, org, res, s, zero, zero, g, cfg, params=params, options=options)
        return jnp.sum(sol.control_points) + sol.cost

    grad = jax.jit(jax.grad(value))
    problems = random_problems(args.seed, args.problems)
    rows = []
    for i in range(args.problems):
        inputs = (jnp.asarray(problems.occupancy[i]), jnp.asarray(problems.origin[i], jnp.float32),
                  jnp.asarray(problems.resolution[i], jnp.float32), jnp.asarray(problems.start[i], jnp.float32),
                  jnp.asarray(problems.goal[i], jnp.float32))
        params = D.plan_params(inputs[3], zero, zero, inputs[4], cfg)
        t_plan = _median(single, inputs, args.repeats)
        t_grad = _median(grad, (params, *inputs), args.repeats)
        rows.append((t_plan, t_grad))
    t = np.array(rows)
    out = {"device": str(jax.devices()[0]), "problems": args.problems, "newton_steps": args.newton_steps,
           "plan_ms": 1e3 * float(np.median(t[:, 0])), "plan_and_gradient_ms": 1e3 * float(np.median(t[:, 1])),
           "ratio_median": float(np.median(t[:, 1] / t[:, 0]))}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main(tyro.cli(Args))
