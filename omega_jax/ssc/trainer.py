"""The training program around the pure steps of :mod:`omega_jax.ssc.train_step`: data, logs, validation, checkpoints,
resumption, scoring, submission files and export. train.py is its command line.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import grain
import jax
import jax.numpy as jnp
import numpy as np
import tensorboardX
from flax import nnx
from tqdm import tqdm

from omega_jax.runtime import parallel
from omega_jax.ssc import checkpoint, data, kitti, metrics, registry, synth, train_step
from omega_jax.ssc.evaluate import format_report
from omega_jax.ssc.train_step import TrainConfig, TrainState

__all__ = ["NonFiniteLoss", "RunLog", "dataset_root", "Session", "open_session", "checkpoint_config", "training_mesh",
           "fit", "evaluate", "report", "predict_split", "export_predict", "load_exported"]  # fmt: skip


class NonFiniteLoss(RuntimeError):
    """A training step produced a NaN or infinite loss or gradient."""


class RunLog:
    """Scalars to TensorBoard (``run_dir/tb``) and to ``run_dir/metrics.jsonl`` (one JSON object per line)."""

    def __init__(self, run_dir: Path, start_step: int = 0):
        """start_step: the step the run starts from (0 fresh, the checkpoint's on resume); rows of later steps,
        written by a run killed after that checkpoint, are dropped from both logs, as they will be written again."""
        run_dir.mkdir(parents=True, exist_ok=True)
        self.path = run_dir / "metrics.jsonl"
        if self.path.exists():
            kitti.write_atomic(self.path, "".join(row + "\n" for row in _rows_up_to(self.path, start_step)).encode())
        self.writer = tensorboardX.SummaryWriter(str(run_dir / "tb"), purge_step=start_step + 1)

    def write(self, step: int, split: str, values: dict[str, float]) -> None:
        for name, value in values.items():
            self.writer.add_scalar(f"{split}/{name}", value, step)
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, "split": split, **values}) + "\n")

    def close(self) -> None:
        self.writer.close()


def _rows_up_to(path: Path, step: int) -> list[str]:
    """The JSONL rows of ``path`` up to ``step``; a last line cut short by a kill is dropped, any other bad line
    is an error naming it."""
    lines = path.read_text().splitlines()
    rows = []
    for number, line in enumerate(lines, 1):
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            if number == len(lines):
                break
            raise ValueError(f"{path}:{number}: not a JSON row ({err})") from err
        if row["step"] <= step:
            rows.append(line)
    return rows


def dataset_root(config: TrainConfig) -> Path:
    """The dataset to train on; without one, a synthetic set in ``run_dir/synthetic``, written on first use."""
    if config.dataset is not None:
        return kitti.dataset_root(config.dataset)
    root = config.run_dir / "synthetic"
    if not (root / "sequences").is_dir():
        synth_config = synth.SynthConfig(
            sequences=config.synthetic_sequences, frames=config.synthetic_frames, test_sequences=1,
            seed=config.seed, voxel_stride=config.frame_stride,
        )  # fmt: skip
        print(f"no --dataset: writing a synthetic SemanticKITTI set to {root}")
        synth.write_dataset(root, synth_config)
    return root


@dataclasses.dataclass(frozen=True)
class Session:
    """What every mode of the program needs: the run's config, dataset, label config and built network."""

    config: TrainConfig
    root: Path
    label_config: kitti.LabelConfig
    model: train_step.Model
    params: Any
    rest: Any

    def frames(self, split: str, frame_stride: int | None = None) -> tuple[data.Frame, ...]:
        stride = self.config.frame_stride if frame_stride is None else frame_stride
        return data.index_split(self.root, split, self.label_config, stride)


def open_session(config: TrainConfig, checkpoint_path: Path | None = None) -> Session:
    """Builds the network of ``config`` (fresh, or with the weights of a train.py checkpoint)."""
    label_config = kitti.load_label_config()
    spec = registry.get_spec(config.model)
    model, params, rest = train_step.build_model(spec, train_step.model_config(config), config.seed)
    if checkpoint_path is not None:
        name, net_config, state = checkpoint.load_inference(checkpoint_path)
        if name != config.model or net_config != model.config:
            raise ValueError(f"{checkpoint_path}: a {name} checkpoint with config {net_config}, but the run builds "
                             f"{config.model} with {model.config}")  # fmt: skip
        _, params, rest = nnx.split(nnx.merge(model.eval_graph, state), nnx.Param, ...)
    return Session(config, dataset_root(config), label_config, model, params, rest)


# ----------------------------------------------------------------------------------------------
# Scoring and prediction
# ----------------------------------------------------------------------------------------------


def checkpoint_config(path: Path, dataset: Path | None = None, eval_batch_size: int | None = None) -> TrainConfig:
    """The training config a checkpoint was made with, optionally on another dataset / evaluation batch size."""
    saved = checkpoint.from_json(TrainConfig, checkpoint.load_meta(checkpoint.latest_step_dir(path))["train_config"])
    changes = {k: v for k, v in (("dataset", dataset), ("eval_batch_size", eval_batch_size)) if v is not None}
    return dataclasses.replace(saved, **changes)


def _eval_batches(session: Session, frames) -> grain.MapDataset:
    source = data.SSCSource(frames, session.label_config, session.config.data)
    return grain.MapDataset.source(source).batch(session.config.eval_batch_size, drop_remainder=False)


def evaluate(session: Session, params, rest, split: str = "valid", eval_step=None) -> np.ndarray:
    """int64 (C, C) confusion of the network over every frame of ``split`` (rows = prediction)."""
    frames = session.frames(split)
    if frames[0].voxel_labels is None:
        raise ValueError(f"split {split!r} of {session.root} has no labels to score against (--predict writes its "
                         f"predictions for the benchmark's server)")
    eval_step = eval_step or train_step.make_eval_step(session.model)
    params, rest = train_step.plain(params), train_step.plain(rest)
    confusion = np.zeros((session.model.config.num_classes,) * 2, np.int64)
    for batch in _eval_batches(session, frames):
        confusion += np.asarray(eval_step(params, rest, train_step.model_batch(batch))[1])
    return confusion


def report(session: Session, split: str = "valid") -> dict:
    """Scores the session's network on ``split``, prints evaluate_completion.py's table, returns the scores."""
    scores = metrics.ssc_scores(evaluate(session, session.params, session.rest, split))
    print(format_report(scores, session.label_config))
    return scores


def _full_grid(config: data.DataConfig, ids: np.ndarray) -> np.ndarray:
    """Class ids of a crop pasted into the files' grid; voxels outside the crop are empty (class 0)."""
    full = np.zeros(config.grid_shape, np.uint8)
    full[tuple(slice(o, o + n) for o, n in zip(config.crop_offset, config.box_shape))] = ids
    return full


def predict_split(session: Session, params, rest, split: str, out: Path) -> int:
    """Writes ``out/sequences/XX/predictions/NNNNNN.label`` (raw ids) for every voxel frame of ``split`` and
    checks the folder with the submission validator; returns the number of files."""
    eval_step = train_step.make_eval_step(session.model)
    params, rest = train_step.plain(params), train_step.plain(rest)
    frames = session.frames(split, frame_stride=1)
    for batch in tqdm(_eval_batches(session, frames), desc=f"predict {split}", unit="batch"):
        ids = np.asarray(eval_step(params, rest, train_step.model_batch(batch))[0])
        for seq, frame, one in zip(batch["sequence"], batch["frame"], ids):
            kitti.write_prediction(out, int(seq), int(frame), _full_grid(session.config.data, one), session.label_config)
    return kitti.validate_submission(out, session.root, session.label_config, split=split)


def export_predict(session: Session, params, rest, path: Path, batch_size: int = 1) -> Path:
    """Serializes the inference function, weights included, with ``jax.export`` to ``path``.

    The artifact maps (points float32 (B, P, 4), point_mask bool (B, P), occupancy uint8 (B, X, Y, Z)) to class
    ids uint8 (B, X, Y, Z) for this device's platform; :func:`load_exported` runs it without the model code.
    """
    graph, num_points = session.model.eval_graph, session.config.data.max_points

    def predict(points, point_mask, occupancy):
        module = nnx.merge(graph, params, rest)
        return registry.logits_to_ids(module(points, point_mask, occupancy).logits)

    shapes = (
        jax.ShapeDtypeStruct((batch_size, num_points, 4), jnp.float32),
        jax.ShapeDtypeStruct((batch_size, num_points), jnp.bool_),
        jax.ShapeDtypeStruct((batch_size, *session.model.config.grid_shape), jnp.uint8),
    )
    blob = jax.export.export(jax.jit(predict))(*shapes).serialize()
    return kitti.write_atomic(path, bytes(blob))


def load_exported(path: Path):
    """The callable of an :func:`export_predict` artifact: ``f(points, point_mask, occupancy) -> ids``."""
    return jax.export.deserialize(bytearray(Path(path).read_bytes())).call


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


def _meta(config: TrainConfig, model: train_step.Model, epoch: int, scores: dict | None = None) -> dict:
    return {"model": config.model, "preset": config.preset, "model_config": model.config, "train_config": config,
            "epoch": epoch, "scores": scores or {}}  # fmt: skip


def _split_state(state: TrainState) -> tuple[dict, dict]:
    model = {"params": state.params, "rest": state.rest}
    train = {"opt_state": state.opt_state, "step": state.step, "key": state.key, "bad_step": state.bad_step}
    return model, train


def _check_finite(state: TrainState, config: TrainConfig, ckpts: checkpoint.CheckpointSet) -> None:
    bad = int(state.bad_step)
    if bad >= 0:
        last = ckpts.last.latest_step()
        kept = (f"The last good checkpoint is step {last} in {config.run_dir / 'checkpoints' / 'last'}."
                if last is not None else "No checkpoint had been written yet.")  # fmt: skip
        raise NonFiniteLoss(
            f"training step {bad} gave a non-finite loss or gradient; the run stopped before applying it. {kept} "
            f"A run with another learning rate or --optim.clip-norm needs a new --run-dir (--resume keeps the "
            f"settings); or check the data."
        )


def training_mesh(config: TrainConfig, devices: int | None = None) -> jax.sharding.Mesh:
    """The mesh of the first ``devices`` devices (None: all); ValueError naming --devices or --batch-size when the
    count is not available or does not divide the batch."""
    mesh = parallel.make_mesh(devices)
    if config.batch_size % mesh.size:
        raise ValueError(f"--batch-size {config.batch_size} does not split over {mesh.size} devices (choose --devices)")
    return mesh


def fit(config: TrainConfig, resume: bool = False, progress: bool = True, devices: int | None = None) -> dict:
    """Trains as ``config`` says; returns {"step", "epoch", "best_iou", "valid": last validation scores}.

    resume: continue from ``run_dir/checkpoints/last`` (same config required), exactly: the same batches, RNG
    and optimizer state as an uninterrupted run. devices: data-parallel over the first N devices (None: all
    visible; the batch size must divide by N); the run's results do not depend on it, so a run may resume on
    another count. Raises NonFiniteLoss when a step is not finite.
    """
    mesh = training_mesh(config, devices)
    ckpts = checkpoint.open_checkpoints(config.run_dir)
    # Before the data and the model are built: a run that would overwrite another's checkpoints stops at once.
    if not resume and ckpts.last.latest_step() is not None:
        raise FileExistsError(f"{config.run_dir}: holds checkpoints; pass --resume to continue, or another --run-dir")
    session = open_session(config)
    train_frames = session.frames("train")
    per_epoch = train_step.steps_per_epoch(len(train_frames), config.batch_size)
    n_steps = train_step.total_steps(config, per_epoch)
    tx = train_step.make_optimizer(config.optim, per_epoch)
    state = train_step.init_state(session.params, session.rest, tx, config.seed)
    dataset = data.make_dataset(train_frames, session.label_config, config.data, batch_size=config.batch_size,
                                train=True, seed=config.seed, epochs=None)  # fmt: skip
    # grain's default reads ahead 500 elements; here an element is a batch (~40 MB at the paper's grid).
    read = grain.ReadOptions(num_threads=config.loader_threads, prefetch_buffer_size=config.prefetch_batches)
    batches = iter(dataset.to_iter_dataset(read))
    if resume:
        state = _resume(ckpts, state, batches, config)
    # Fresh and restored states alike go to the mesh, so a fresh and a resumed run compile the same program (and
    # share its compilation-cache entry).
    state = parallel.replicate(state, mesh)
    log = RunLog(config.run_dir, int(state.step))
    step_fn, eval_step = train_step.make_train_step(session.model, tx, mesh), train_step.make_eval_step(session.model)
    summary = {"best_iou": _best_iou(ckpts), "valid": {}}
    step = int(state.step)
    bar = tqdm(total=n_steps, initial=step, desc="train", unit="step", disable=not progress)
    tick, tick_step = time.perf_counter(), step
    try:
        while step < n_steps:
            state, out = step_fn(state, parallel.shard_leading(train_step.model_batch(next(batches)), mesh))
            step += 1
            epoch_end = step % per_epoch == 0
            if step % config.log_every == 0 or epoch_end or step == n_steps:
                out = jax.device_get(out)
                _check_finite(state, config, ckpts)
                seconds = (time.perf_counter() - tick) / (step - tick_step)
                tick, tick_step = time.perf_counter(), step
                row = {k: float(v) for k, v in out.items()} | {"step_time_s": seconds,
                                                                 "samples_per_s": config.batch_size / seconds}
                log.write(step, "train", row)
                bar.set_postfix(loss=f"{row['loss']:.3f}", step_s=f"{seconds:.2f}", samples_s=f"{row['samples_per_s']:.1f}")
            bar.update(1)
            if (epoch_end and (step // per_epoch) % config.eval_every == 0) or step == n_steps:
                summary["valid"] = _validate(session, state, eval_step, log, step)
                summary["best_iou"] = max(summary["best_iou"], summary["valid"]["iou"])
                _save(ckpts, state, batches, config, session.model, step // per_epoch, summary["valid"])
            elif step % config.checkpoint_every == 0:
                _check_finite(state, config, ckpts)
                _save(ckpts, state, batches, config, session.model, step // per_epoch)
            else:
                continue
            # The next row's step time leaves out validating and saving (and counts only the steps after them).
            tick, tick_step = time.perf_counter(), step
    finally:
        bar.close()
        log.close()
        ckpts.close()
    return {"step": step, "epoch": step // per_epoch, **summary}


def _best_iou(ckpts: checkpoint.CheckpointSet) -> float:
    step = ckpts.best.best_step()
    if step is None:
        return 0.0
    return float(checkpoint.load_meta(Path(ckpts.best.directory) / str(step))["scores"].get("iou", 0.0))


def _validate(session: Session, state: TrainState, eval_step, log: RunLog, step: int) -> dict:
    confusion = evaluate(session, state.params, state.rest, "valid", eval_step)
    full = metrics.ssc_scores(confusion)
    scores = train_step.scores_row(full, session.label_config)
    log.write(step, "valid", scores)
    tqdm.write(f"step {step}: {format_report(full, session.label_config)}")
    return scores


def _save(ckpts, state: TrainState, batches, config: TrainConfig, model, epoch: int, scores: dict | None = None):
    model_part, train_part = _split_state(state)
    meta = _meta(config, model, epoch, scores)
    checkpoint.save(ckpts.last, int(state.step), model_part, train_part, batches.get_state(), meta)
    if scores is not None:
        checkpoint.save(ckpts.best, int(state.step), model_part, train_part, batches.get_state(), meta,
                        metrics={"iou": scores["iou"]})  # fmt: skip


def _resume(ckpts: checkpoint.CheckpointSet, state: TrainState, batches, config: TrainConfig) -> TrainState:
    if ckpts.last.latest_step() is None:
        raise FileNotFoundError(f"--resume: {config.run_dir / 'checkpoints' / 'last'} holds no checkpoint")
    model_part, train_part = _split_state(state)
    model_part, train_part, data_state, meta = checkpoint.restore(ckpts.last, model_part, train_part)
    # Through from_json, so that fields newer than the checkpoint compare at their defaults; the run's folder
    # may have moved.
    saved = checkpoint.to_json(checkpoint.from_json(TrainConfig, meta["train_config"]))
    now = checkpoint.to_json(config)
    saved["run_dir"] = now["run_dir"]
    if saved != now:
        changed = sorted(k for k in now if saved.get(k) != now[k])
        raise ValueError(f"--resume: the run in {config.run_dir} was started with other settings ({', '.join(changed)})")
    batches.set_state(data_state)
    state = TrainState(**model_part, **train_part)
    step = ckpts.last.latest_step()
    if meta["scores"] and step not in ckpts.best.all_steps():
        # Killed between writing a validated step's "last" and its "best": write the best one now.
        checkpoint.save(ckpts.best, step, model_part, train_part, data_state, meta, metrics={"iou": meta["scores"]["iou"]})
    return state
