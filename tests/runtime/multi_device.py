"""The multi-device checks of tests/runtime/test_parallel.py, run in a process of its own with simulated CPU devices.

    XLA_FLAGS=--xla_force_host_platform_device_count=8 python tests/runtime/multi_device.py train MODEL DATASET OUT.npz
    XLA_FLAGS=--xla_force_host_platform_device_count=8 python tests/runtime/multi_device.py rollout OUT.npz

``train``: one train step of a network's tiny preset on a real pipeline batch (one sample per device), on one device
and data-parallel over all, with plain SGD at learning rate 1 so that the parameter change is the gradient; saves
both steps' parameters, batch statistics and metrics; then one step of ``trainer.fit`` over all devices. ``rollout``: the same worlds in the closed loop on one device
and split over all (more devices than worlds, so the padding is used); saves the per-world metrics and traces.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import numpy as np
import optax

from omega_jax.loop import closed_loop
from omega_jax.loop import config as loop_config
from omega_jax.runtime import parallel
from omega_jax.sim import simulator
from omega_jax.ssc import data, train_step, trainer


def train(model: str, dataset: Path, out: Path) -> None:
    crop = data.DataConfig(crop_offset=(0, 112, 0), crop_shape=(32, 32, 16), max_points=16_000)
    config = train_step.TrainConfig(model=model, preset="tiny", dataset=dataset, data=crop, frame_stride=1,
                                  batch_size=jax.device_count(), seed=3)  # fmt: skip
    session = trainer.open_session(config)
    frames = session.frames("train")
    # train.py's first batch (the same call as trainer.fit's).
    pipeline = data.make_dataset(frames, session.label_config, config.data, batch_size=config.batch_size, train=True,
                                 seed=config.seed, epochs=None)  # fmt: skip
    batch = train_step.model_batch(next(iter(pipeline.to_iter_dataset())))
    tx = optax.sgd(1.0)
    params, rest = jax.device_get((session.params, session.rest))  # host copies: each step donates its state
    results = {f"init/param/{i}": x for i, x in enumerate(jax.tree.leaves(params))}
    for name, mesh in (("one", None), ("all", parallel.make_mesh())):
        state = train_step.init_state(params, rest, tx, config.seed)
        step = train_step.make_train_step(session.model, tx, mesh)
        if mesh is not None:
            state, batch_in = parallel.replicate(state, mesh), parallel.shard_leading(batch, mesh)
        else:
            batch_in = batch
        new, metrics = step(state, batch_in)
        results[f"{name}/devices"] = np.asarray(len(jax.tree.leaves(new.params)[0].sharding.device_set))
        results |= {f"{name}/metric/{k}": np.asarray(v) for k, v in metrics.items()}
        results |= {f"{name}/param/{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(new.params))}
        results |= {f"{name}/rest/{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(new.rest))}
    # The whole program data-parallel: one logged step (its loss is the step's, before the update), a validation
    # and the checkpoints of replicated arrays.
    run = dataclasses.replace(config, max_steps=1, log_every=1, run_dir=out.parent / "run")
    summary = trainer.fit(run, progress=False, devices=jax.device_count())
    rows = [json.loads(line) for line in (run.run_dir / "metrics.jsonl").read_text().splitlines()]
    results["fit/loss"] = np.asarray([r["loss"] for r in rows if r["split"] == "train"])
    results["fit/iou"] = np.asarray(summary["valid"]["iou"])
    np.savez(out, **results)


def rollout(out: Path) -> None:
    cfg = loop_config.LoopConfig(time_limit=2.0)
    results, loops = {}, {}
    for name, mesh, order in (("one", None, 1), ("all", parallel.make_mesh(), 1), ("all_reversed", parallel.make_mesh(), -1)):
        loop = loops.setdefault(name.split("_")[0], closed_loop.ClosedLoop(cfg, mesh=mesh))
        layouts = simulator.sample_layouts(loop.sim, jax.random.key(0), jax.device_count() - 2)
        layouts = jax.tree.map(lambda a: a[::order], layouts)
        ws, trace = loop.run(layouts)
        first = loop.init(parallel.pad_leading(layouts, jax.device_count()) if mesh else layouts)
        results[f"{name}/devices"] = np.asarray(len(first.outcome.sharding.device_set))
        back = lambda a, axis=0: np.flip(np.asarray(a), axis) if order < 0 else np.asarray(a)  # noqa: E731
        results |= {f"{name}/{k}": back(v) for k, v in closed_loop.trial_metrics(ws).items()}
        results |= {f"{name}/trace_{f.name}": back(getattr(trace, f.name), 1) for f in dataclasses.fields(trace)}
    np.savez(out, **results)


if __name__ == "__main__":
    if sys.argv[1] == "train":
        train(sys.argv[2], Path(sys.argv[3]), Path(sys.argv[4]))
    else:
        rollout(Path(sys.argv[2]))
