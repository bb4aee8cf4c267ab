"""Gradient tuning of the planner's cost weights: adam (optax) on a differentiable objective over a training set of
problems, with the implicit gradients of ``planning.differentiable``; a paired comparison of the tuned and the
default planner on held-out problems; the tuned weights saved as JSON and read back into a ``PlannerConfig``
(``save_tuned`` / ``load_tuned``: ``planning.config_paths``'s, re-exported here).

The parameters are the solver's weights named in ``TuneConfig.params`` (``OptimizerConfig`` fields, each the
default times exp(u), u the optimised log-factor, starting at 0). Per training problem i, at the plan's
stationary point Q*(theta) with its discrete parts held fixed (``differentiable.solve``), the objective is

    w_energy E_i / E0_i + w_duration T_i / T0_i + w_clearance relu(c_min - C_i)^2 + w_limits V_i

E: ``differentiable.curve_energy`` with the objective's w_air; T: the duration (held fixed by the solve, so its
gradient is zero: a term for the record); C: ``differentiable.soft_clearance`` on the raw grid's distance field
(temperature ``clearance_temperature``); V: the mean over the curve of relu(|v| - v_max)^2 + relu(|a| - a_max)^2
at the base config's limits; E0, T0 the default plan's. The mean runs over the problems whose plans converged
(``DiffPlan.converged``). Every ``refresh`` steps the discrete forward is run again at the current weights (a new
program each time: the config is static), so the fixed parts follow the weights.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from omega_jax.experiments.problems import Problems
from omega_jax.experiments.sweep import distance_fields, planner_inputs, run_planner
from omega_jax.geometry.bspline import evaluate_bspline
from omega_jax.planning import differentiable as D
from omega_jax.planning.config_paths import config_value, load_tuned, save_tuned, with_value
from omega_jax.planning.inflated_map import make_map
from omega_jax.planning.planner import PlannerConfig, pair_term
from omega_jax.stats.bootstrap import bootstrap_interval, bootstrap_mean_interval

__all__ = ["TUNABLE", "ObjectiveConfig", "TuneConfig", "compare", "fixed_plans", "load_tuned", "loss_fn", "objective", "references",
           "save_tuned", "tune_weights", "tuned_config"]

TUNABLE = ("lambda_smooth", "lambda_collision", "lambda_feasibility", "lambda_terminal", "lambda_curvature")


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
    """The tuning objective's weights (module doc): w_energy, w_duration (per the default plan's value), w_clearance
    (1/m^2) below c_min m of soft clearance (temperature clearance_temperature m), w_limits (s^2/m^2); w_air the
    energy's flying weight; samples: times along the curve."""

    w_energy: float = 1.0
    w_duration: float = 0.0
    w_clearance: float = 100.0
    c_min: float = 0.2
    clearance_temperature: float = 0.02
    w_limits: float = 10.0
    w_air: float = 10.0
    samples: int = 64


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """params: the tuned ``OptimizerConfig`` weights (of ``TUNABLE``); steps of adam at ``learning_rate`` (on the
    log-factors); max_log_factor: the trust region, |u| <= this after each step (0: none; log 2 keeps each weight
    within a factor 2 of its default, where the discrete parts held fixed still describe the plans); refresh: steps between re-runs of the discrete forward (0: only at the start); newton_steps of the
    solve's polish (more than the default: the weights move Q* further than rounding does)."""

    params: tuple[str, ...] = TUNABLE
    steps: int = 30
    learning_rate: float = 0.1
    max_log_factor: float = 0.693
    refresh: int = 10
    newton_steps: int = 8
    objective: ObjectiveConfig = ObjectiveConfig()


def tuned_config(base: PlannerConfig, params: tuple[str, ...], log_factors) -> PlannerConfig:
    """``base`` with each solver weight in ``params`` multiplied by exp(log_factors[k])."""
    config = base
    for name, u in zip(params, np.asarray(log_factors, float)):
        config = with_value(config, f"solver.{name}", float(getattr(base.solver, name) * math.exp(u)))
    return config


def fixed_plans(problems: Problems, config: PlannerConfig) -> D.FixedPlan:
    """The discrete forwards (``differentiable.plan_fixed``, {p, v} term) of every problem, leading axis B."""
    term = pair_term(config)

    def one(occ, origin, res, start, vel, acc, goal, movers, goal_vel):
        m = make_map(occ, origin, res, config.robot_radius, config.max_inflation_voxels)
        return D.plan_fixed(term, m, start, vel, acc, goal, config, movers, goal_vel)

    return jax.jit(jax.vmap(one))(*planner_inputs(problems))


def objective(plan: D.DiffPlan, field: jax.Array, reference: jax.Array, base: PlannerConfig,
              cfg: ObjectiveConfig) -> jax.Array:
    """The objective () of one plan (module doc) on its raw grid's distance field (X, Y, Z) m; reference (2,): the
    default plan's energy and duration."""
    energy = D.curve_energy(plan.control_points, plan.mask, plan.dt, plan.fixed.problem.z_ground, cfg.w_air,
                            cfg.samples)
    clearance = D.soft_clearance(plan, field, cfg.samples, cfg.clearance_temperature)
    t = jnp.linspace(0.0, 1.0, cfg.samples) * plan.duration
    _, vel, acc = evaluate_bspline(plan.control_points, plan.mask, plan.dt, t)
    norm = lambda x: jnp.sqrt(jnp.sum(x**2, -1) + 1e-12)
    limits = jnp.mean(jax.nn.relu(norm(vel) - base.v_max) ** 2 + jax.nn.relu(norm(acc) - base.a_max) ** 2)
    return (cfg.w_energy * energy / reference[0] + cfg.w_duration * plan.duration / reference[1]
            + cfg.w_clearance * jax.nn.relu(cfg.c_min - clearance) ** 2 + cfg.w_limits * limits)


def references(fixed: D.FixedPlan, cfg: ObjectiveConfig) -> jax.Array:
    """(B, 2): the energy (``curve_energy`` with the objective's w_air) and duration of the forward plans of
    ``fixed`` (leading axis B), the objective's scales (floored at 1e-6)."""
    energy = jax.vmap(lambda r, z: D.curve_energy(r.control_points, r.mask, r.dt, z, cfg.w_air, cfg.samples))(
        fixed.result, fixed.problem.z_ground)
    return jnp.maximum(jnp.stack([energy, fixed.result.duration], -1), 1e-6)


def loss_fn(base: PlannerConfig, cfg: TuneConfig):
    """The training loss: (log_factors (P,), fixed (B, ...), fields (B, X, Y, Z), reference (B, 2), use (B,)) ->
    (mean objective over the converged plans in ``use``, (per-problem objective (B,), converged (B,))); its dtype
    follows ``fixed`` (``differentiable.to_dtype`` it for float64)."""
    term = pair_term(base)
    options = D.SolveOptions(newton_steps=cfg.newton_steps)

    def per_problem(u, fixed, field, reference):
        params = D.plan_params(fixed.start_pos, fixed.start_vel, fixed.start_acc, fixed.goal, base, fixed.x0.dtype)
        params = params.replace(**{n: getattr(params, n) * jnp.exp(u[k]) for k, n in enumerate(cfg.params)})
        plan = D.solve(term, params, fixed, options)
        return objective(plan, field, reference, base, cfg.objective), plan.converged

    def loss(u, fixed, fields, reference, use):
        values, converged = jax.vmap(per_problem, in_axes=(None, 0, 0, 0))(u, fixed, fields, reference)
        keep = jax.lax.stop_gradient(converged & use)
        mean = jnp.sum(jnp.where(keep, values, 0.0)) / jnp.maximum(1, jnp.sum(keep))
        return mean, (values, converged)

    return loss


def tune_weights(problems: Problems, base: PlannerConfig = PlannerConfig(), cfg: TuneConfig = TuneConfig(),
         progress: bool = True) -> dict:
    """Adam on the objective over ``problems`` (module doc). Returns {"params": names, "log_factors": (P,),
    "values": {solver.name: tuned value}, "history": per step {"step", "loss", "converged", "log_factors"}}; the
    problems whose default plan failed are left out (``use``)."""
    unknown = [n for n in cfg.params if n not in TUNABLE]
    if unknown or not cfg.params:
        raise ValueError(f"--tune.params {unknown or '()'}: choose from {TUNABLE}")
    fields = jnp.asarray(distance_fields(problems), jnp.float32)
    loss = jax.jit(jax.value_and_grad(loss_fn(base, cfg), has_aux=True))
    optimiser = optax.adam(cfg.learning_rate)
    u = jnp.zeros(len(cfg.params), jnp.float32)
    state = optimiser.init(u)
    fixed = fixed_plans(problems, base)
    use = np.asarray(fixed.result.success)
    reference = references(fixed, cfg.objective)
    history = []
    for step in tqdm(range(cfg.steps + 1), desc="tune", disable=not progress):
        if step and cfg.refresh and step % cfg.refresh == 0 and step < cfg.steps:
            fixed = fixed_plans(problems, tuned_config(base, cfg.params, u))
        (value, (_, converged)), grad = loss(u, fixed, fields, reference, jnp.asarray(use))
        history.append({"step": step, "loss": float(value), "converged": int(np.sum(np.asarray(converged) & use)),
                        "log_factors": np.asarray(u).tolist()})
        if step == cfg.steps:
            break
        updates, state = optimiser.update(jnp.where(jnp.isfinite(grad), grad, 0.0), state, u)
        u = optax.apply_updates(u, updates)
        if cfg.max_log_factor:
            u = jnp.clip(u, -cfg.max_log_factor, cfg.max_log_factor)
    config = tuned_config(base, cfg.params, u)
    return {"params": list(cfg.params), "log_factors": np.asarray(u).tolist(),
            "values": {f"solver.{n}": config_value(config, f"solver.{n}") for n in cfg.params}, "history": history,
            "train_problems": len(problems), "train_used": int(use.sum())}


def compare(problems: Problems, base: PlannerConfig, tuned: PlannerConfig, batch: int = 256, pool_size: int = 64,
            w_air: float = 10.0) -> dict:
    """The default (``base``) and the ``tuned`` AGR-Planner on the same problems, paired: each one's success rate,
    the plans only one of them succeeded on, and over the problems both succeeded on, for energy, duration,
    smoothness and clearance: both means, the mean paired difference tuned - default with its bootstrap 95 %
    interval (``stats.bootstrap``, problems resampled), and the relative change of the mean
    (mean tuned / mean default - 1) with its bootstrap interval."""
    fields = distance_fields(problems)
    runs = {name: run_planner("agr", problems, config, fields, batch, pool_size, w_air)
            for name, config in (("default", base), ("tuned", tuned))}
    a, b = runs["default"][0], runs["tuned"][0]
    both = a.success & b.success
    out = {"problems": len(problems), "success_default": float(np.mean(a.success)), "success_tuned": float(np.mean(b.success)),
           "only_default": int(np.sum(a.success & ~b.success)), "only_tuned": int(np.sum(b.success & ~a.success)),
           "both": int(both.sum()), "ms_per_plan_default": 1e3 * runs["default"][1] / len(problems),
           "ms_per_plan_tuned": 1e3 * runs["tuned"][1] / len(problems)}
    relative = lambda s, axis: np.mean(s[..., 1], axis=axis) / np.mean(s[..., 0], axis=axis) - 1.0
    for name in ("energy", "duration", "smoothness", "clearance"):
        pairs = np.stack([np.asarray(getattr(a, name), float)[both], np.asarray(getattr(b, name), float)[both]], -1)
        diff = pairs[:, 1] - pairs[:, 0]
        lo, hi = bootstrap_mean_interval(diff)
        rlo, rhi = bootstrap_interval(pairs, relative)
        out |= {f"{name}_default": float(pairs[:, 0].mean()) if both.any() else math.nan,
                f"{name}_tuned": float(pairs[:, 1].mean()) if both.any() else math.nan,
                f"{name}_diff": float(diff.mean()) if both.any() else math.nan, f"{name}_diff_lo": lo,
                f"{name}_diff_hi": hi, f"{name}_relative": float(relative(pairs, 0)) if both.any() else math.nan,
                f"{name}_relative_lo": rlo, f"{name}_relative_hi": rhi}
    return out
