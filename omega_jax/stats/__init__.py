"""Statistics shared by the evaluation and the experiments, with no dependency on the rest of the package."""

from omega_jax.stats.bootstrap import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, bootstrap_interval, bootstrap_mean_interval

__all__ = ["bootstrap", "BOOTSTRAP_RESAMPLES", "BOOTSTRAP_SEED", "bootstrap_interval", "bootstrap_mean_interval"]
