"""Gradient tuning (experiments.tune): the training loss's gradient against float64 central differences of
re-solves (discrete parts fixed) on converged plans, a few adam steps, the paired comparison of a planner with
itself, and the tuned config (saving and reading it back: tests/planning/test_config_paths.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.experiments import tune
from omega_jax.experiments.problems import random_problems
from omega_jax.experiments.sweep import distance_fields
from omega_jax.planning import differentiable as D
from omega_jax.planning.planner import PlannerConfig

BASE = PlannerConfig()
CFG = tune.TuneConfig(steps=2, refresh=0)


@pytest.fixture(scope="module")
def problems():
    return random_problems(5, 3)


@pytest.fixture(scope="module")
def fixed(problems):
    return tune.fixed_plans(problems, BASE)


def test_loss_gradient_matches_float64_central_differences(problems, fixed):
    with jax.enable_x64(True):
        f64 = D.to_dtype(fixed, jnp.float64)
        fields = jnp.asarray(distance_fields(problems), jnp.float64)
        reference = tune.references(f64, CFG.objective)
        loss = tune.loss_fn(BASE, CFG)
        u0 = jnp.array([0.05, -0.05, 0.05, 0.0, 0.02], jnp.float64)
        _, (_, converged) = loss(u0, f64, fields, reference, jnp.ones(len(problems), bool))
        use = np.asarray(converged) & np.asarray(fixed.result.success)
        assert use.sum() >= 2
        value = jax.jit(lambda u: loss(u, f64, fields, reference, jnp.asarray(use))[0])
        grad = jax.jit(jax.grad(value))(u0)
        h = 1e-5
        fd = jnp.array([(value(u0 + h * e) - value(u0 - h * e)) / (2 * h) for e in jnp.eye(u0.size)])
        assert float(jnp.linalg.norm(grad)) > 1e-4
        assert float(jnp.linalg.norm(grad - fd) / jnp.linalg.norm(fd)) <= 1e-3, (grad, fd)


def test_adam_steps_lower_the_training_loss(problems):
    out = tune.tune_weights(problems, BASE, CFG, progress=False)
    losses = [h["loss"] for h in out["history"]]
    assert len(losses) == CFG.steps + 1 and np.all(np.isfinite(losses))
    assert losses[-1] < losses[0]
    assert set(out["values"]) == {f"solver.{n}" for n in tune.TUNABLE}
    assert out["train_used"] >= 2
    assert np.all(np.abs(out["log_factors"]) <= CFG.max_log_factor + 1e-6)


def test_a_planner_compared_with_itself_differs_by_nothing(problems):
    out = tune.compare(problems, BASE, BASE, batch=3, pool_size=2)
    assert out["success_default"] == out["success_tuned"] and out["only_default"] == out["only_tuned"] == 0
    for name in ("energy", "duration", "clearance"):
        assert out[f"{name}_diff"] == 0.0 and out[f"{name}_relative"] == 0.0
        assert out[f"{name}_diff_lo"] == out[f"{name}_diff_hi"] == 0.0


def test_tuned_config_scales_the_weights_and_unknown_params_are_refused():
    config = tune.tuned_config(BASE, ("lambda_smooth", "lambda_collision"), [np.log(2.0), np.log(0.5)])
    assert config.solver.lambda_smooth == pytest.approx(2 * BASE.solver.lambda_smooth)
    assert config.solver.lambda_collision == pytest.approx(0.5 * BASE.solver.lambda_collision)
    with pytest.raises(ValueError, match="--tune.params"):
        tune.tune_weights(random_problems(0, 1), BASE, tune.TuneConfig(params=("v_max",)))
