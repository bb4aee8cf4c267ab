"""Shared pytest set-up: the slow/gpu markers, a persistent compilation cache for repeat runs, the order in
which pytest-xdist hands out the test files (``-n 2 --dist loadfile`` in pyproject.toml), and a small synthetic
SemanticKITTI set for the training tests."""

import dataclasses
import os

# Two xdist workers share one accelerator: neither may take 75% of its memory up front.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# The video tests render offscreen (as rollout.py does): mujoco picks its GL back end when first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import pytest  # noqa: E402

from omega_jax.runtime import compile_cache  # noqa: E402
from omega_jax.ssc import synth  # noqa: E402

compile_cache.enable()
# Tests compare against float32/float64 references: no TF32 matrix products on GPUs.
jax.config.update("jax_default_matmul_precision", "highest")


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="also run tests marked slow")


# The files that compile the biggest programs (training steps, the closed loop) go first, so the two workers end
# together instead of one starting the longest file last. Measured order, slowest first.
FIRST = ("test_trainer.py", "test_baselines.py", "test_closed_loop.py", "test_occmamba.py", "test_rollout_cli.py",
         "test_parallel.py")


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: FIRST.index(item.path.name) if item.path.name in FIRST else len(FIRST))
    skip_slow = pytest.mark.skip(reason="slow: run with --runslow")
    skip_gpu = pytest.mark.skip(reason="needs a GPU backend")
    on_cpu = jax.default_backend() == "cpu"
    for item in items:
        if "slow" in item.keywords and not config.getoption("--runslow"):
            item.add_marker(skip_slow)
        if "gpu" in item.keywords and on_cpu:
            item.add_marker(skip_gpu)


@pytest.fixture(scope="module")
def synthetic_dataset(tmp_path_factory):
    """Sequences 00 (train) and 08 (valid) of 8 scans each and an unlabelled 11, a voxel frame per scan."""
    root = tmp_path_factory.mktemp("synthetic")
    lidar = dataclasses.replace(synth.LidarConfig(), azimuths=512)
    synth.write_dataset(root, synth.SynthConfig(sequences=2, frames=8, test_sequences=1, voxel_stride=1, lidar=lidar))
    return root
