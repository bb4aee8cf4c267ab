"""The B-spline optimiser's cost: its terms, each a pure function of the control points (gradients by ``jax.grad``).

Control points q (N, 3) m with mask (N,) (the first n valid), knot interval dt s. The terms, each () and unweighted:

- ``smoothness_cost`` Js (m^2): squared jerk of the control polygon, sum |Q_i+3 - 3Q_i+2 + 3Q_i+1 - Q_i|^2.
- collision Jc: a ``CollisionTerm``'s cost (EGO's {p, v} barrier, m^3, or the ESDF baseline's distance penalty).
- ``feasibility_cost`` Jf: per-axis hinge^2 of the velocity control points over v_max (m^2/s^2, divided by dt^2 as
  EGO codes it) plus that of the acceleration control points over a_max (m^2/s^4).
- ``terminal_cost`` Jt (m^2): squared distance of the curve's end p(T) to the goal (EGO-Swarm's free end).
- ``curvature_cost`` Jn (1/m^2): hinge^2 of the ground turning rate (``ground_curvatures``, 1/m) over kappa_max on
  consecutive ground points (angle by atan2(|a x b|, a . b), never arccos).
- ``fitness_cost`` Jfit (m^2): anisotropic distance of the knots to a reference curve's (refine stage).
- ``dynamic_cost`` Jd (m^3): cubic hinge of each control point's gap to the moving obstacles' constant-velocity
  predictions at its knot time (EGO-Swarm's swarm term).

``cost_terms`` evaluates them all (``CostTerms``) from the optimiser's variables (``assemble``: the fixed rows of a
``Problem`` and the ground points' z on the floor); ``weighted_cost`` sums them. ``feasibility_ratio`` is the
velocity/acceleration excess the time re-allocation stretches dt by.
"""

from __future__ import annotations

from typing import Any, Protocol

import flax.struct
import jax
import jax.numpy as jnp

from omega_jax.geometry.bspline import derivative_control_points, num_valid
from omega_jax.planning.inflated_map import OccupancyMap
from omega_jax.planning.movers import mover_gaps

__all__ = [
    "CollisionTerm",
    "CostTerms",
    "Problem",
    "assemble",
    "cost_terms",
    "curvature_cost",
    "dynamic_cost",
    "feasibility_cost",
    "feasibility_ratio",
    "fitness_cost",
    "ground_curvatures",
    "smoothness_cost",
    "terminal_cost",
    "variable_mask",
    "weighted_cost",
]

_EPS = 1e-9


@flax.struct.dataclass
class Problem:
    """What the cost needs besides the variables: fixed rows ``base`` (N, 3), ``free`` (N,) and ``mask``
    (N,) rows, ``dt`` s, ``goal`` (3,) m, ``z_ground`` () m, refine ``reference`` (N, 3) knots, and
    ``movers`` (M, 5) or None: per moving obstacle x, y (m) at the curve's t = 0, vx, vy (m/s) and the
    collision radius (m, its radius plus the robot's) of a vertical cylinder of unbounded height."""

    base: jax.Array
    free: jax.Array
    mask: jax.Array
    dt: jax.Array
    goal: jax.Array
    z_ground: jax.Array
    reference: jax.Array
    movers: jax.Array | None = None


@flax.struct.dataclass
class CostTerms:
    """Unweighted cost terms, each ()."""

    smoothness: jax.Array
    collision: jax.Array
    feasibility: jax.Array
    terminal: jax.Array
    curvature: jax.Array
    fitness: jax.Array
    dynamic: jax.Array


class CollisionTerm(Protocol):
    """A collision model: a differentiable cost and how it reacts to rebounds and restarts.

    ``data`` is the model's pytree (pairs and guide, or a distance field); ``rows`` (N,) marks the
    control points the collision cost acts on; ``ground`` (N,) the frozen-z points.
    """

    def cost(self, data: Any, m: OccupancyMap, q: jax.Array, rows: jax.Array) -> jax.Array: ...

    def new_hits(self, data: Any, m: OccupancyMap, q: jax.Array, rows: jax.Array) -> jax.Array: ...

    def on_rebound(self, data: Any, m: OccupancyMap, q: jax.Array, rows: jax.Array, ground: jax.Array) -> tuple[Any, jax.Array]: ...

    def on_restart(self, data: Any, m: OccupancyMap, q: jax.Array, rows: jax.Array, ground: jax.Array) -> tuple[Any, jax.Array]: ...


def assemble(x: jax.Array, problem: Problem, ground: jax.Array) -> jax.Array:
    """Control points (N, 3) from variables x (N, 3): fixed rows from ``base``, ground z on the floor."""
    q = jnp.where(problem.free[:, None], x, problem.base)
    return q.at[:, 2].set(jnp.where(ground, problem.z_ground, q[:, 2]))


def variable_mask(problem: Problem, ground: jax.Array) -> jax.Array:
    """(N, 3) bool: the entries of the variables that the cost depends on (``assemble`` takes the others from
    ``base`` or the floor): the free rows, less the z of the ground points."""
    return problem.free[:, None] & ~(ground[:, None] & (jnp.arange(3) == 2))


def _rows(mask: jax.Array, lo: int, hi_from_end: int) -> jax.Array:
    """(N,) bool: lo <= i <= n - 1 - hi_from_end."""
    i = jnp.arange(mask.shape[0])
    return (i >= lo) & (i <= num_valid(mask) - 1 - hi_from_end)


def smoothness_cost(q: jax.Array, mask: jax.Array) -> jax.Array:
    """Sum of squared jerk differences |Q_i+3 - 3Q_i+2 + 3Q_i+1 - Q_i|^2 over valid windows (m^2)."""
    jerk = q[3:] - 3 * q[2:-1] + 3 * q[1:-2] - q[:-3]
    valid = _rows(mask, 0, 3)[:-3]
    return jnp.sum(jnp.where(valid[:, None], jerk**2, 0.0))


def feasibility_cost(q: jax.Array, mask: jax.Array, dt: jax.Array, v_max: float, a_max: float) -> jax.Array:
    """EGO's per-axis hinge^2 on |V| - v_max (divided by dt^2) and |A| - a_max."""
    vel, acc, _ = derivative_control_points(q, dt)
    v_ex = jnp.maximum(jnp.abs(vel) - v_max, 0.0) ** 2
    a_ex = jnp.maximum(jnp.abs(acc) - a_max, 0.0) ** 2
    v_rows = _rows(mask, 0, 1)[:-1]
    a_rows = _rows(mask, 0, 2)[:-2]
    return jnp.sum(jnp.where(v_rows[:, None], v_ex, 0.0)) / dt**2 + jnp.sum(jnp.where(a_rows[:, None], a_ex, 0.0))


def terminal_cost(q: jax.Array, mask: jax.Array, goal: jax.Array) -> jax.Array:
    """|p(T) - goal|^2 with p(T) = (Q_n-3 + 4 Q_n-2 + Q_n-1) / 6 (m^2)."""
    n = num_valid(mask)
    end = (q[n - 3] + 4 * q[n - 2] + q[n - 1]) / 6.0
    return jnp.sum((end - goal) ** 2)


def ground_curvatures(q: jax.Array, mask: jax.Array, ground: jax.Array):
    """Turning rate kappa_i = phi_i / ((|a| + |b|) / 2) (N-2,) 1/m at vertex Q_i+1 of the xy segments
    a = Q_i+1 - Q_i, b = Q_i+2 - Q_i+1, phi = atan2(|a x b|, a . b); and which triples are all-ground
    and valid. The mean length (TABV divides by |a|) keeps the short, slow segments of a start from
    rest from reading as sharp turns."""
    a = (q[1:-1] - q[:-2])[:, :2]
    b = (q[2:] - q[1:-1])[:, :2]
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    dot = jnp.sum(a * b, -1)
    # Degenerate (zero-length) segments: feed atan2 a safe (0, 1) so neither value nor gradient is NaN.
    degenerate = cross**2 + dot**2 < 1e-12
    phi = jnp.arctan2(jnp.where(degenerate, 0.0, jnp.abs(cross)), jnp.where(degenerate, 1.0, dot))
    mean_length = 0.5 * (jnp.sqrt(jnp.sum(a * a, -1) + 1e-6) + jnp.sqrt(jnp.sum(b * b, -1) + 1e-6))
    kappa = phi / mean_length
    triple = ground[:-2] & ground[1:-1] & ground[2:] & _rows(mask, 0, 2)[:-2]
    return kappa, triple


def curvature_cost(q: jax.Array, mask: jax.Array, ground: jax.Array, kappa_max: float) -> jax.Array:
    """Sum over ground triples of max(0, kappa - kappa_max)^2 (1/m^2)."""
    kappa, triple = ground_curvatures(q, mask, ground)
    return jnp.sum(jnp.where(triple, jnp.maximum(kappa - kappa_max, 0.0) ** 2, 0.0))


def fitness_cost(q: jax.Array, mask: jax.Array, reference: jax.Array) -> jax.Array:
    """EGO's anisotropic fit of knots (Q_i-1 + 4Q_i + Q_i+1)/6 to reference knots r_i-1 (tangential error
    1/25 as costly as lateral), i = 2..n-3; reference (N, 3), tangent from its neighbours."""
    knots = (q[:-2] + 4 * q[1:-1] + q[2:]) / 6.0  # knot i-1 for i = 1..N-2
    err = knots[1:] - reference[1:-2]  # i = 2..N-2 vs r_i-1
    tangent = reference[2:-1] - reference[:-3]
    tangent = tangent / jnp.sqrt(jnp.sum(tangent**2, -1, keepdims=True) + _EPS)
    along = jnp.sum(err * tangent, -1)
    lateral = jnp.sum(err**2, -1) - along**2
    rows = _rows(mask, 2, 2)[2:-1]
    return jnp.sum(jnp.where(rows, along**2 / 25.0 + lateral, 0.0))


def dynamic_cost(q: jax.Array, rows: jax.Array, dt: jax.Array, movers: jax.Array, margin: float) -> jax.Array:
    """Sum over control points i of ``rows`` and movers of max(0, margin - gap)^3 (m^3), where gap is the
    xy distance beyond the collision radius between q_i and the mover's predicted position at q_i's knot
    time (i - 1) dt (a cubic B-spline passes near q_i then)."""
    t = (jnp.arange(q.shape[0]) - 1.0) * dt
    gap = mover_gaps(movers, q[:, :2], t)
    return jnp.sum(jnp.where(rows[:, None], jnp.maximum(margin - gap, 0.0) ** 3, 0.0))


def cost_terms(x, problem: Problem, ground, cfg, term: CollisionTerm, data, m: OccupancyMap, refine):
    """All terms of the cost at variables x (N, 3); ground (N,) the frozen-z points, cfg the optimiser's config
    (``OptimizerConfig``: v_max, a_max, kappa_max, mover_margin), term and data the collision model and its pytree.
    ``refine`` (bool, traced or not) selects the fitness stage: collision and terminal are zero there, fitness zero
    otherwise. Every term is computed either way, so one loop body serves both stages of ``optimize``."""
    q = assemble(x, problem, ground)
    mask = problem.mask
    zero = jnp.zeros((), q.dtype)
    return CostTerms(
        smoothness=smoothness_cost(q, mask),
        collision=jnp.where(refine, zero, term.cost(data, m, q, problem.free)),
        feasibility=feasibility_cost(q, mask, problem.dt, cfg.v_max, cfg.a_max),
        terminal=jnp.where(refine, zero, terminal_cost(q, mask, problem.goal)),
        curvature=curvature_cost(q, mask, ground, cfg.kappa_max),
        fitness=jnp.where(refine, fitness_cost(q, mask, problem.reference), zero),
        dynamic=zero if problem.movers is None else dynamic_cost(q, problem.free, problem.dt, problem.movers,
                                                                 cfg.mover_margin),
    )


def weighted_cost(terms: CostTerms, cfg, lambda_collision) -> jax.Array:
    """The weighted sum () of the terms: cfg's lambda_* weights, ``lambda_collision`` (traced: a restart doubles it)
    in place of cfg's."""
    return (
        cfg.lambda_smooth * terms.smoothness
        + lambda_collision * terms.collision
        + cfg.lambda_feasibility * terms.feasibility
        + cfg.lambda_terminal * terms.terminal
        + cfg.lambda_curvature * terms.curvature
        + cfg.lambda_fitness * terms.fitness
        + cfg.lambda_dynamic * terms.dynamic
    )


def feasibility_ratio(q: jax.Array, mask: jax.Array, dt: jax.Array, v_max: float, a_max: float) -> jax.Array:
    """EGO's max(max|V_axis| / v_max, sqrt(max|A_axis| / a_max)) over valid derivative points."""
    vel, acc, _ = derivative_control_points(q, dt)
    v = jnp.max(jnp.where(_rows(mask, 0, 1)[:-1, None], jnp.abs(vel), 0.0))
    a = jnp.max(jnp.where(_rows(mask, 0, 2)[:-2, None], jnp.abs(acc), 0.0))
    return jnp.maximum(v / v_max, jnp.sqrt(a / a_max))
