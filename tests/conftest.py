"""Shared pytest set-up: the slow/gpu markers and a persistent compilation cache for repeat runs."""

import os

import jax
import pytest

jax.config.update("jax_compilation_cache_dir", os.environ.get("OMEGA_JAX_CACHE", os.path.expanduser("~/.cache/omega_jax/jax")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
# Tests compare against float32/float64 references: no TF32 matrix products on GPUs.
jax.config.update("jax_default_matmul_precision", "highest")


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="also run tests marked slow")


def pytest_collection_modifyitems(config, items):
    skip_slow = pytest.mark.skip(reason="slow: run with --runslow")
    skip_gpu = pytest.mark.skip(reason="needs a GPU backend")
    on_cpu = jax.default_backend() == "cpu"
    for item in items:
        if "slow" in item.keywords and not config.getoption("--runslow"):
            item.add_marker(skip_slow)
        if "gpu" in item.keywords and on_cpu:
            item.add_marker(skip_gpu)
