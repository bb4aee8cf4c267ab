"""Data-parallel training and world-parallel rollouts on 8 simulated CPU devices (tests/runtime/multi_device.py, in
its own process: the device count is fixed when jax starts) against the same runs on one device."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import train
from agreement import LOOP_HORIZON_TICKS
from omega_jax.evaluation import protocol
from omega_jax.runtime import parallel

REPO = Path(__file__).resolve().parents[2]
DEVICES = 8


# 8 simulated devices share the CPU's cores, so a device may reach a collective minutes after the others: XLA's
# default of 40 s before it aborts the process is too short on a busy 2-core machine.
XLA_FLAGS = (f"--xla_force_host_platform_device_count={DEVICES} --xla_cpu_collective_timeout_seconds=1800 "
             "--xla_cpu_collective_call_terminate_timeout_seconds=1800")


def _run(*args: str) -> None:
    flags = f"{os.environ.get('XLA_FLAGS', '')} {XLA_FLAGS}".strip()  # an instruction-set limit set for the tests too
    env = os.environ | {"XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu",
                        "JAX_COMPILATION_CACHE_DIR": jax.config.jax_compilation_cache_dir or ""}  # fmt: skip
    proc = subprocess.run([sys.executable, "tests/runtime/multi_device.py", *args], cwd=REPO, env=env,
                          capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]


@pytest.mark.parametrize("model", ["lmscnet", pytest.param("occmamba", marks=pytest.mark.slow)])
def test_data_parallel_step_equals_one_device(model, synthetic_dataset, tmp_path):
    """One SGD step (learning rate 1: the parameter change is the gradient) on a batch of 8, split over 8 devices,
    gives the one-device gradients, metrics and batch statistics up to float32 reduction order. Per-device batch
    statistics (one sample each) would differ from the global ones by far more than the tolerance."""
    _run("train", model, str(synthetic_dataset), str(tmp_path / "train.npz"))
    r = np.load(tmp_path / "train.npz")
    assert r["one/devices"] == 1 and r["all/devices"] == DEVICES
    metrics = [k.split("/", 1)[1] for k in r.files if k.startswith("one/metric/")]
    assert {"metric/loss", "metric/grad_norm"} <= set(metrics)
    for name in metrics:
        np.testing.assert_allclose(r[f"all/{name}"], r[f"one/{name}"], rtol=1e-5, err_msg=name)
    params = [k.split("/", 1)[1] for k in r.files if k.startswith("one/param/")]
    grads = {p: (r[f"init/{p}"] - r[f"one/{p}"], r[f"init/{p}"] - r[f"all/{p}"]) for p in params}
    scale = max(np.abs(one).max() for one, _ in grads.values())
    assert scale > 1e-3  # a real gradient
    for name, (one, many) in grads.items():
        np.testing.assert_allclose(many, one, rtol=1e-4, atol=1e-5 * scale, err_msg=name)
    # trainer.fit over 8 devices took the same first batch: its logged loss is the step's.
    np.testing.assert_allclose(r["fit/loss"], [r["one/metric/loss"]], rtol=1e-5)
    assert 0.0 <= r["fit/iou"] <= 1.0
    rest = [k.split("/", 1)[1] for k in r.files if k.startswith("one/rest/")]
    assert rest  # the networks have batch statistics
    for name in rest:
        np.testing.assert_allclose(r[f"all/{name}"], r[f"one/{name}"], rtol=1e-5, atol=1e-6, err_msg=name)


@pytest.mark.cross_program
def test_sharded_rollouts_equal_one_device(tmp_path):
    """6 worlds split over 8 devices (padded to 8, one per device) against one device, and against themselves in
    the other order. Every device runs the same program on its own world, so the worlds in the other order give
    bit-identical runs. The one-device run is another program (a batch of 6, which XLA may round differently),
    so it agrees over the first replan period (tests/agreement.py): the same outcomes and modes, positions up to
    rounding; later, the closed loop may turn a last-bit difference into another replan."""
    _run("rollout", str(tmp_path / "rollout.npz"))
    r = np.load(tmp_path / "rollout.npz")
    assert r["all/devices"] == r["all_reversed/devices"] == DEVICES and r["one/devices"] == 1
    assert r["one/trace_pos"].shape == r["all/trace_pos"].shape == (20, DEVICES - 2, 3)
    for key in [k.split("/", 1)[1] for k in r.files if k.startswith("all/") and k != "all/devices"]:
        np.testing.assert_array_equal(r[f"all_reversed/{key}"], r[f"all/{key}"], err_msg=key)
    n = LOOP_HORIZON_TICKS
    for key in ("trace_outcome", "trace_airborne"):
        np.testing.assert_array_equal(r[f"all/{key}"][:n], r[f"one/{key}"][:n], err_msg=key)
    # Rounding differences start at about 1e-6 m and grow with the closed loop.
    np.testing.assert_allclose(r["all/trace_pos"][:n], r["one/trace_pos"][:n], atol=5e-4)
    # The worlds moved: the comparison is of real trajectories.
    assert np.all(r["one/path_length"] > 0.5)


def test_command_lines_reject_bad_device_counts(tmp_path):
    too_many = str(jax.device_count() + 1)
    with pytest.raises(SystemExit, match=f"--devices {too_many}"):
        train.main(["--devices", too_many, "--run-dir", str(tmp_path / "run")])
    with pytest.raises(SystemExit, match=f"--devices {too_many}"):
        protocol.check_args(protocol.ProtocolConfig(devices=int(too_many)))
    assert not (tmp_path / "run").exists()  # nothing written before the check


def test_mesh_and_shard_errors():
    with pytest.raises(ValueError, match="--devices 0"):
        parallel.make_mesh(0)
    with pytest.raises(ValueError, match=f"--devices {jax.device_count() + 1}"):
        parallel.make_mesh(jax.device_count() + 1)
    mesh = parallel.make_mesh(1)
    padded = parallel.pad_leading({"a": np.arange(5.0)}, 4)
    np.testing.assert_array_equal(padded["a"], [0, 1, 2, 3, 4, 4, 4, 4])
    assert parallel.pad_leading({"a": np.arange(4.0)}, 4)["a"].shape == (4,)
    with pytest.raises(ValueError, match="leading axis"):
        parallel.shard_leading({"x": np.float32(1.0)}, mesh)
