"""omega_jax: OMEGA (OccMamba perception + AGR-Planner) in JAX, one subpackage per concept of the paper.

- :mod:`omega_jax.geometry`: obstacle primitives, the ray caster and sensor models, uniform cubic B-splines;
- :mod:`omega_jax.ssc`: semantic scene completion: OccMamba and its baselines, SemanticKITTI data, training;
- :mod:`omega_jax.planning`: AGR-Planner and the ESDF baseline;
- :mod:`omega_jax.sim`: the MJX simulation of the air-ground robot in the paper's worlds;
- :mod:`omega_jax.mapping`: the robot's local map with the query-based update of predictions;
- :mod:`omega_jax.loop`: the closed loop joining them, and simulated worlds as SemanticKITTI data;
- :mod:`omega_jax.evaluation`: results tables, figures and videos of closed-loop runs;
- :mod:`omega_jax.runtime`: device meshes, the compilation cache, machine facts;
- :mod:`omega_jax.devtools`: kernel profiles and benchmark problems (imported by no runtime module).

Data flows one way (``docs/architecture.md``): ssc, planning, sim and mapping need none of each other; only loop
and evaluation join them. Each subpackage re-exports its modules' public names (``__all__``).
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
