"""Training checkpoints with orbax: the state pytree, the data iterator's position and the run's config as JSON.

A run directory holds ``checkpoints/last`` (the newest two, for ``--resume``) and ``checkpoints/best`` (the one
with the highest validation completion IoU). Each step folder has four items: ``model`` (parameters and batch
statistics) and ``train`` (optimizer state, step, RNG), both arrays in orbax's standard format, ``data`` (the
grain iterator state, JSON) and ``meta`` (model name, model config, training config, epoch and metrics, JSON).
Inference reads ``model`` and ``meta`` alone. Nothing is unpickled; orbax writes to a temporary folder and renames it, so a
killed run never leaves a half-written checkpoint behind.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from omega_jax.ssc import registry

__all__ = ["PRETRAINED_DIR", "to_json", "from_json", "CheckpointSet", "open_checkpoints", "save", "restore",
           "latest_step_dir", "load_meta", "model_config",
           "load_inference"]

# The networks shipped with the package (checkpoints of this format).
PRETRAINED_DIR = Path(__file__).parent / "pretrained"


def to_json(value: Any) -> Any:
    """JSON-ready form of (nested) frozen dataclasses, paths, tuples and numpy scalars."""
    if dataclasses.is_dataclass(value):
        return {f.name: to_json(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def _tuples(value: Any) -> Any:
    """JSON lists back to the tuples that frozen configs hold."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def from_json(cls: type, value: dict) -> Any:
    """A frozen dataclass ``cls`` from :func:`to_json` output: nested dataclasses, paths and tuples restored."""
    hints = typing.get_type_hints(cls)
    fields = {}
    for f in dataclasses.fields(cls):
        if f.name not in value:
            continue
        kinds = [t for t in (typing.get_args(hints[f.name]) or (hints[f.name],)) if t is not type(None)]
        v = value[f.name]
        if v is not None and dataclasses.is_dataclass(kinds[0]):
            v = from_json(kinds[0], v)
        elif v is not None and kinds[0] is Path:
            v = Path(v)
        fields[f.name] = _tuples(v)
    return cls(**fields)


@dataclasses.dataclass(frozen=True)
class CheckpointSet:
    """The two checkpoint managers of a run directory."""

    last: ocp.CheckpointManager
    best: ocp.CheckpointManager

    def close(self) -> None:
        self.last.close()
        self.best.close()


def _manager(path: Path, **options) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        path.absolute(),
        options=ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False, **options),
        item_names=("model", "train", "data", "meta"),
    )


def open_checkpoints(run_dir: Path, keep_last: int = 2) -> CheckpointSet:
    """Managers for ``run_dir/checkpoints/{last,best}``; best keeps one, ranked by ``metrics['iou']``."""
    root = Path(run_dir) / "checkpoints"
    return CheckpointSet(
        last=_manager(root / "last", max_to_keep=keep_last),
        best=_manager(root / "best", max_to_keep=1, best_fn=lambda m: m["iou"], best_mode="max"),
    )


def save(manager: ocp.CheckpointManager, step: int, model: Any, train: Any, data_state: dict, meta: dict,
         metrics=None) -> None:
    """Writes one checkpoint (blocking): model and training pytrees, iterator state and metadata."""
    args = ocp.args.Composite(
        model=ocp.args.StandardSave(model), train=ocp.args.StandardSave(train), data=ocp.args.JsonSave(data_state),
        meta=ocp.args.JsonSave(to_json(meta)),
    )
    manager.save(step, args=args, metrics=metrics)
    manager.wait_until_finished()


def restore(manager: ocp.CheckpointManager, model: Any, train: Any, step: int | None = None):
    """(model, train, data iterator state, meta) of ``step`` (default: the newest), onto the structures (arrays or
    ``jax.ShapeDtypeStruct``) of ``model`` and ``train``."""
    step = manager.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"{manager.directory}: no checkpoint to restore")
    args = ocp.args.Composite(
        model=ocp.args.StandardRestore(model), train=ocp.args.StandardRestore(train), data=ocp.args.JsonRestore(),
        meta=ocp.args.JsonRestore(),
    )
    out = manager.restore(step, args=args)
    return out.model, out.train, out.data, out.meta


def latest_step_dir(path: str | Path) -> Path:
    """The step folder a user means by ``path``: a step folder itself, a manager folder (its newest step), or a
    run directory (its best checkpoint, else its last)."""
    path = Path(path)
    if (path / "meta").is_dir():
        return path
    for candidate in (path, path / "checkpoints" / "best", path / "checkpoints" / "last"):
        steps = sorted((p for p in candidate.glob("*") if p.name.isdigit() and (p / "meta").is_dir()),
                       key=lambda p: int(p.name))  # fmt: skip
        if steps:
            return steps[-1]
    raise FileNotFoundError(f"{path}: not a checkpoint, checkpoint folder or run directory (no */meta found)")


def load_meta(step_dir: Path) -> dict:
    """The ``meta`` item of a step folder."""
    return ocp.Checkpointer(ocp.JsonCheckpointHandler()).restore(Path(step_dir).absolute() / "meta")


def model_config(meta: dict):
    """The model config a checkpoint was trained with (rebuilt through its preset, every field overridden)."""
    fields = {k: _tuples(v) for k, v in meta["model_config"].items()}
    return registry.make_config(meta["model"], meta["preset"], **fields)


def load_inference(path: str | Path) -> tuple[str, Any, nnx.State]:
    """(model name, model config, nnx state in eval mode) of a train.py checkpoint, for inference.

    path: a step folder, a checkpoint folder or a run directory (see :func:`latest_step_dir`).
    """
    step_dir = latest_step_dir(path)
    meta = load_meta(step_dir)
    spec, config = registry.get_spec(meta["model"]), model_config(meta)
    abstract = nnx.eval_shape(lambda: spec.module(config, rngs=nnx.Rngs(0)))
    graphdef, params, rest = nnx.split(abstract, nnx.Param, ...)
    # Onto this process's default device, whichever device the checkpoint was written from (e.g. a GPU).
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), {"params": params, "rest": rest})
    restored = ocp.Checkpointer(ocp.StandardCheckpointHandler()).restore(
        step_dir.absolute() / "model", args=ocp.args.StandardRestore(target)
    )
    model = nnx.merge(graphdef, restored["params"], restored["rest"])
    model.eval()
    return meta["model"], config, nnx.state(model)
