"""Rotor power model against momentum theory."""

import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.sim.robot import GRAVITY
from omega_jax.sim.rotor_power import EnergyConfig, power


def test_rotor_coefficient_is_momentum_theory():
    cfg = EnergyConfig()
    # Ideal induced power of one rotor T sqrt(T / (2 rho A)), divided by the figure of merit.
    t = 3.0
    ideal = t * np.sqrt(t / (2 * cfg.air_density * np.pi * cfg.prop_radius**2))
    assert cfg.rotor_coeff * t**1.5 == pytest.approx(ideal / cfg.figure_of_merit)
    assert cfg.rotor_coeff == pytest.approx(8.73, abs=0.01)  # design/sim.md 4.4


def test_power_sums_rotors_and_adds_avionics():
    cfg = EnergyConfig()
    u = jnp.array([[1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 0.0, 0.0]])
    p = np.asarray(power(cfg, u))
    assert p[1] == pytest.approx(cfg.avionics_power)
    assert p[0] == pytest.approx(cfg.rotor_coeff * sum(x**1.5 for x in (1, 2, 3, 4)) + cfg.avionics_power, rel=1e-6)
    hover = float(power(cfg, jnp.full(4, 1.5 * GRAVITY / 4)))
    assert 240 < hover < 270  # about 260 W for a 1.5 kg robot
