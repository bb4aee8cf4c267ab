"""Electrical power of the robot from its rotor thrusts (momentum theory with a figure of merit, plus avionics)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["EnergyConfig", "power"]


@dataclasses.dataclass(frozen=True)
class EnergyConfig:
    """Rotor and avionics parameters: 5-inch propellers, figure of merit, air density (SI units)."""

    prop_radius: float = 0.0635
    figure_of_merit: float = 0.65
    air_density: float = 1.225
    avionics_power: float = 10.0  # W, drawn in every mode

    @property
    def rotor_coeff(self) -> float:
        """k in P = k T^1.5 (W / N^1.5): 1 / (FM sqrt(2 rho A))."""
        area = np.pi * self.prop_radius**2
        return float(1.0 / (self.figure_of_merit * np.sqrt(2 * self.air_density * area)))


def power(cfg: EnergyConfig, thrusts: jax.Array) -> jax.Array:
    """Total electrical power (W) for rotor thrusts (..., 4) N: sum k T^1.5 + avionics."""
    return cfg.rotor_coeff * jnp.sum(jnp.maximum(thrusts, 0.0) ** 1.5, axis=-1) + cfg.avionics_power
