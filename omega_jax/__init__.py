"""omega_jax: OMEGA (OccMamba perception + AGR-Planner) in JAX.

Import the submodules you need, e.g. ``from omega_jax import ssm``; each module states its public API
in ``__all__``.
"""

__version__ = "0.1.0"
