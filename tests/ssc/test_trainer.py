"""The training program on a small synthetic set: logs and checkpoints, exact resumption after SIGKILL, the NaN
stop, the export round trip, and the --eval-only / --predict command lines (learning: test_training_learns.py)."""

import contextlib
import dataclasses
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import train
from omega_jax.runtime import parallel
from omega_jax.ssc import checkpoint, data, kitti, train_step, trainer

REPO = Path(__file__).resolve().parents[2]
# A 32 x 32 x 16 crop in front of the sensor: the road, the curbs and the nearest objects, small enough for CPU.
CROP = data.DataConfig(crop_offset=(0, 112, 0), crop_shape=(32, 32, 16), max_points=16_000)


@pytest.fixture(scope="module")
def dataset(synthetic_dataset):
    return synthetic_dataset


def _config(dataset, run_dir, **overrides):
    base = dict(preset="tiny", dataset=dataset, data=CROP, frame_stride=1, batch_size=2, epochs=50, max_steps=8,
                run_dir=run_dir, log_every=2, checkpoint_every=4, seed=3)  # fmt: skip
    return train_step.TrainConfig(**(base | overrides))


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    """An uninterrupted 8-step run: 2 epochs of the 8 training frames at batch 2."""
    config = _config(dataset, tmp_path_factory.mktemp("run"))
    with contextlib.redirect_stdout(io.StringIO()) as printed:
        summary = trainer.fit(config, progress=False)
    return config, summary | {"printed": printed.getvalue()}


def _params(run_dir: Path):
    _, _, state = checkpoint.load_inference(Path(run_dir) / "checkpoints" / "last")
    return jax.tree.leaves(state)


def test_run_writes_logs_and_checkpoints(trained):
    config, summary = trained
    assert summary["step"] == 8 and summary["epoch"] == 2
    rows = [json.loads(line) for line in (config.run_dir / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if r["split"] == "train"]
    valid_rows = [r for r in rows if r["split"] == "valid"]
    assert [r["step"] for r in train_rows] == [2, 4, 6, 8] and [r["step"] for r in valid_rows] == [4, 8]
    assert all(np.isfinite(r["loss"]) and r["samples_per_s"] > 0 for r in train_rows)
    assert {"iou", "precision", "recall", "miou", "iou_car"} <= set(valid_rows[-1])
    assert summary["best_iou"] == max(r["iou"] for r in valid_rows)
    # Each validation prints the official table (evaluate_completion.py's block, every class).
    printed = summary["printed"]
    assert printed.count("IoU Cmpltn =") == 2 and printed.count("IoU class 1 [car]") == 2
    assert f"IoU Cmpltn =\t{np.round(valid_rows[-1]['iou'] * 100, 2)}" in printed
    assert list((config.run_dir / "tb").glob("events.out.tfevents.*"))
    meta = checkpoint.load_meta(checkpoint.latest_step_dir(config.run_dir))
    assert meta["scores"]["iou"] == summary["best_iou"]  # the run directory resolves to its best checkpoint
    assert checkpoint.from_json(train_step.TrainConfig, meta["train_config"]) == config


def test_resume_after_sigkill_is_exact(trained, dataset, tmp_path):
    config, _ = trained
    run_dir = tmp_path / "killed"
    # A checkpoint every 3 steps: the kill after step 3's resumes mid-epoch (4 steps per epoch), data iterator too.
    killed = dataclasses.replace(config, run_dir=run_dir, checkpoint_every=3)
    script = (
        "import sys, dataclasses; from pathlib import Path; from omega_jax.ssc import checkpoint, train_step, trainer;"
        f"config = checkpoint.from_json(train_step.TrainConfig, {checkpoint.to_json(killed)!r});"
        "trainer.fit(config, progress=False)"
    )
    # The same compilation cache and numerics settings as this process (conftest), so that the compiled step is
    # shared and the two runs execute the same program.
    env = os.environ | {"PYTHONUNBUFFERED": "1", "JAX_COMPILATION_CACHE_DIR": jax.config.jax_compilation_cache_dir,
                        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5", "JAX_DEFAULT_MATMUL_PRECISION": "highest"}
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, env=env)
    step_3 = run_dir / "checkpoints" / "last" / "3"
    # About 3 min alone on a 2-core box; over 15 min once, sharing it with the other worker's 8-device test.
    deadline = time.monotonic() + 1800
    while not (step_3 / "meta").is_dir() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before it could be killed"
    if not (step_3 / "meta").is_dir():
        proc.kill()
        proc.wait()
        pytest.fail("the run wrote no step-3 checkpoint within 30 min")
    proc.send_signal(signal.SIGKILL)  # after the checkpoint of step 3 (mid-epoch 1), before step 8
    proc.wait()
    assert checkpoint.open_checkpoints(run_dir).last.latest_step() < 8
    summary = trainer.fit(killed, resume=True, progress=False)
    assert summary["step"] == 8
    for a, b in zip(_params(config.run_dir), _params(run_dir), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="started with other settings.*seed"):
        trainer.fit(dataclasses.replace(killed, seed=4), resume=True, progress=False)
    with pytest.raises(FileExistsError, match="pass --resume"):
        trainer.fit(killed, progress=False)


def test_non_finite_step_keeps_the_state_and_stops(trained, tmp_path):
    config, _ = trained
    session = trainer.open_session(config, config.run_dir)
    # The optimizer, mesh and device placement of fit(), so that the step is the program fit() compiled.
    tx = train_step.make_optimizer(config.optim, train_step.steps_per_epoch(len(session.frames("train")), config.batch_size))
    mesh = trainer.training_mesh(config)
    state = train_step.init_state(session.params, session.rest, tx, config.seed)
    leaves, tree = jax.tree.flatten(state.params)
    poisoned = state.replace(params=jax.tree.unflatten(tree, [leaves[0].at[(0,) * leaves[0].ndim].set(jnp.nan)] + leaves[1:]))
    poisoned = parallel.replicate(poisoned, mesh)
    before = [np.asarray(x) for x in jax.tree.leaves(poisoned.params)]
    batch = next(iter(data.make_dataset(session.frames("train"), session.label_config, config.data, batch_size=2, train=True)))
    step = train_step.make_train_step(session.model, tx, mesh)
    after, out = step(poisoned, parallel.shard_leading(train_step.model_batch(batch), mesh))
    assert not np.isfinite(float(out["loss"]))
    assert int(after.bad_step) == 0 and int(after.step) == 0
    for a, b in zip(before, jax.tree.leaves(after.params)):
        np.testing.assert_array_equal(a, np.asarray(b))
    with pytest.raises(trainer.NonFiniteLoss, match="training step 0 gave a non-finite loss.*checkpoint is step 8"):
        trainer._check_finite(after, config, checkpoint.open_checkpoints(config.run_dir))
    fresh = dataclasses.replace(config, run_dir=tmp_path)
    with pytest.raises(trainer.NonFiniteLoss, match="No checkpoint had been written yet"):
        trainer._check_finite(after, fresh, checkpoint.open_checkpoints(tmp_path))


def test_resume_writes_the_best_checkpoint_a_kill_left_out(trained, tmp_path):
    """Killed after a validated step's "last" checkpoint, before its "best" one, and while a log row was being
    written: the resumed run writes "best" from "last" and drops the cut row and the rows after its step."""
    config, _ = trained
    run_dir = tmp_path / "run"
    shutil.copytree(config.run_dir, run_dir)
    shutil.rmtree(run_dir / "checkpoints" / "best")
    log = run_dir / "metrics.jsonl"
    rows = log.read_text().splitlines()
    log.write_text("\n".join(rows + [json.dumps({"step": 9, "split": "train", "loss": 1.0}), '{"step": 1']))
    copy = dataclasses.replace(config, run_dir=run_dir)
    summary = trainer.fit(copy, resume=True, progress=False)
    valid = [json.loads(r) for r in rows if json.loads(r)["split"] == "valid"]
    assert summary["best_iou"] == valid[-1]["iou"]
    assert checkpoint.open_checkpoints(run_dir).best.all_steps() == [8]
    assert checkpoint.load_meta(run_dir / "checkpoints" / "best" / "8")["scores"]["iou"] == valid[-1]["iou"]
    assert log.read_text().splitlines() == rows


def test_export_round_trip(trained, tmp_path):
    config, _ = trained
    session = trainer.open_session(config, config.run_dir)
    path = trainer.export_predict(session, session.params, session.rest, tmp_path / "tiny.jax")
    run = trainer.load_exported(path)
    frames = session.frames("valid")
    batch = train_step.model_batch(data.load_sample(frames[0], session.label_config, config.data))
    batch = {k: v[None] for k, v in batch.items()}
    eval_step = train_step.make_eval_step(session.model)
    ids, _ = eval_step(session.params, session.rest, batch)
    np.testing.assert_array_equal(run(batch["points"], batch["point_mask"], batch["occupancy"]), ids)
    # The plain-dict arguments (the fast dispatch) are the same weights: same leaves, same prediction.
    params = train_step.plain(session.params)
    assert type(params) is dict and train_step.plain(params) is params
    for a, b in zip(jax.tree.leaves(session.params), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(eval_step(params, train_step.plain(session.rest), batch)[0], ids)


def test_eval_and_predict_command_lines(trained, capsys, tmp_path):
    config, summary = trained
    scores = train.main(["--run-dir", str(config.run_dir), "--eval-only"])
    assert scores["iou"] == pytest.approx(summary["best_iou"])
    assert f"IoU Cmpltn =\t{np.round(scores['iou'] * 100, 2)}" in capsys.readouterr().out
    out = tmp_path / "submission"
    assert train.main(["--run-dir", str(config.run_dir), "--predict", "--predictions", str(out)]) == {"predictions": 8}
    pred = kitti.read_voxel_labels(kitti.prediction_path(out, 11, 0))
    assert pred.shape == kitti.GRID_SHAPE
    for argv, message in ((["--eval-only", "--predict"], "choose one of"),
                          (["--eval-only", "--split", "test"], "split 'test' .* has no labels"),
                          (["--eval-only", "--epochs", "3", "--remat"], "--epochs, --remat do not apply to a checkpoint"),
                          (["--split", "valid"], "--split apply to --eval-only")):
        with pytest.raises(SystemExit, match=message):
            train.main(["--run-dir", str(config.run_dir), *argv])
