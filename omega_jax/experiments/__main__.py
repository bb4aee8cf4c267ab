"""``python -m omega_jax.experiments``: the experiments' command line (``cli.main``)."""

from omega_jax.experiments.cli import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
