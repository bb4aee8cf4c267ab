"""Training, validation and prediction of the completion networks: pure jitted steps over an explicit state.

``make_train_step`` and ``make_eval_step`` return jitted functions of (state, batch); ``fit`` is the loop around
them (data, logging, validation, checkpoints), ``evaluate`` scores a split and ``predict_split`` writes the
submission files. Everything the loop needs is in a frozen :class:`TrainConfig`; train.py is the command line.

The state is a :class:`TrainState` of plain pytrees (parameters, the rest of the model state such as batch
statistics, the optax state, the step and the RNG key), donated to the step. A step whose loss or gradients are
not finite leaves the state unchanged and records itself in ``state.bad_step``, so the loop can stop with the
last good state intact without a host round trip per step.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import optax
from flax import nnx

from omega_jax.runtime import parallel
from omega_jax.ssc import data, kitti, metrics, registry

__all__ = [
    "OptimConfig",
    "TrainConfig",
    "RECIPES",
    "tiny_synthetic",
    "paper",
    "TrainState",
    "Model",
    "build_model",
    "make_optimizer",
    "init_state",
    "make_train_step",
    "make_eval_step",
    "plain",
    "model_batch",
    "model_config",
    "scores_row",
    "steps_per_epoch",
    "total_steps",
    "DEVICE_KEYS",
]

# The keys of a pipeline batch that go to the device (sequence and frame numbers stay on the host).
DEVICE_KEYS = ("points", "point_mask", "occupancy", "point_labels", "label", "label_1_2", "label_1_4", "label_1_8")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW with a per-epoch exponential learning-rate decay (the SSC-RS / OccMamba recipe)."""

    lr: float = 1e-3
    """AdamW's initial learning rate"""
    weight_decay: float = 0.05
    """AdamW's decoupled weight decay"""
    lr_decay: float = 0.98
    """factor per epoch (staircase)"""
    b1: float = 0.9
    """AdamW's first-moment decay"""
    b2: float = 0.999
    """AdamW's second-moment decay"""
    eps: float = 1e-8
    """AdamW's denominator epsilon"""
    clip_norm: float | None = None
    """global gradient-norm clip (the reference uses none)"""


# TrainConfig fields passed on to the network's config, each with its value that means "the network's own".
_NET_SWITCHES = {"remat": False, "sem_mamba": None, "geo_mamba": None, "scan_order": None}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run. ``dataset=None`` trains on a synthetic dataset written to ``run_dir/synthetic``."""

    model: str = "occmamba"
    """network: occmamba, ssc_rs, or another name in omega_jax.ssc.registry.MODELS"""
    preset: str = "tiny"
    """the network's width preset (paper, tiny)"""
    dataset: Path | None = None
    """SemanticKITTI root (sequences/XX); None: generate the synthetic set"""
    data: data.DataConfig = data.DataConfig()
    frame_stride: int = 5
    """keep the voxel frames whose scan number divides by N (the official data has one every 5 scans, so 5 keeps
    all of them, 10 every second one)"""
    synthetic_sequences: int = 2
    """synthetic: labelled sequences (00 train, 08 valid, then more train); one unlabelled test sequence is added"""
    synthetic_frames: int = 20
    """synthetic: scans per sequence (a voxel frame every frame_stride scans)"""
    optim: OptimConfig = OptimConfig()
    batch_size: int = 6
    """training samples per step (split over --devices)"""
    epochs: int = 80
    """an epoch is frames // batch_size steps; batches run on across epochs, so no frame is left out for good"""
    max_steps: int | None = None
    """stop after this many steps in all (None: epochs x steps per epoch)"""
    seed: int = 0
    """initialisation, shuffling, augmentation and dropout"""
    run_dir: Path = Path("runs/occmamba")
    """logs (metrics.jsonl, tb/) and checkpoints (checkpoints/last, checkpoints/best)"""
    log_every: int = 10
    """steps between metric fetches (tqdm, TensorBoard, JSONL); also the NaN check"""
    checkpoint_every: int = 200
    """steps between checkpoints for --resume (one is also written after every validation)"""
    eval_every: int = 1
    """epochs between validations (the last epoch is always validated)"""
    eval_batch_size: int = 1
    """validation and prediction samples per call"""
    loader_threads: int = 4
    """threads reading and augmenting training batches"""
    prefetch_batches: int = 8
    """training batches read ahead (host memory: about 40 MB each at the paper's grid and batch)"""
    mixed_precision: bool = False
    """bfloat16 convolutions and linears (scans, statistics and losses stay float32)"""
    remat: bool = False
    """recompute the stages' activations (semantic stages, geometry ResBlocks, Mamba layers, U-Net) in the backward
    pass instead of keeping them (OccMamba, SSC-RS): less memory per sample, more compute"""
    sem_mamba: bool | None = None
    """the paper's ablation: Sem-Mamba on (True) or off (False); None: the network's own (OccMamba on, SSC-RS off)"""
    geo_mamba: bool | None = None
    """the paper's ablation: Geo-Mamba on or off; None: the network's own"""
    scan_order: str | None = None
    """the Mamba layers' scan order, raster (the reference) or bidirectional; None: the network's own"""

    def __post_init__(self):
        net_fields = {f.name for f in dataclasses.fields(registry.make_config(self.model, self.preset))}
        for name in _net_switches(self):
            if name not in net_fields:
                raise ValueError(f"TrainConfig.{name}: network {self.model!r} has no {name} option")
        if self.scan_order not in (None, "raster", "bidirectional"):
            raise ValueError(f"TrainConfig.scan_order must be raster or bidirectional, got {self.scan_order!r}")
        for name in ("batch_size", "epochs", "log_every", "checkpoint_every", "eval_every", "eval_batch_size",
                     "frame_stride", "loader_threads", "prefetch_batches"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")


def _net_switches(config: TrainConfig) -> dict:
    return {name: getattr(config, name) for name, own in _NET_SWITCHES.items() if getattr(config, name) != own}


def tiny_synthetic() -> TrainConfig:
    """The default: the tiny network on a 32 x 32 x 16 crop (6.4 m ahead, 6.4 m across, the road up to 1.2 m)
    of synthetic scans, 10 epochs of 20 frames: the loss falls and the IoU rises within minutes on a CPU."""
    crop = data.DataConfig(crop_offset=(0, 112, 0), crop_shape=(32, 32, 16), max_points=60_000)
    return TrainConfig(preset="tiny", data=crop, frame_stride=1, batch_size=2, epochs=10,
                       run_dir=Path("runs/tiny_synthetic"), log_every=5, checkpoint_every=50)  # fmt: skip


def paper() -> TrainConfig:
    """The paper's recipe: OccMamba at the reference widths, batch 6, 80 epochs, AdamW 1e-3 / 0.05, x0.98 per epoch."""
    return TrainConfig(preset="paper", batch_size=6, epochs=80, run_dir=Path("runs/occmamba_paper"))


RECIPES: dict[str, Callable[[], TrainConfig]] = {"tiny-synthetic": tiny_synthetic, "paper": paper}


@flax.struct.dataclass
class TrainState:
    """params / rest: ``nnx.State`` of the model split into ``nnx.Param`` and everything else (batch statistics);
    opt_state: optax state; step: int32 (); key: uint32 PRNG key data; bad_step: int32 (), -1 until a step's loss
    or gradients are not finite, then that step (and the state stays as it was before it)."""

    params: Any
    rest: Any
    opt_state: Any
    step: jax.Array
    key: jax.Array
    bad_step: jax.Array


@dataclasses.dataclass(frozen=True)
class Model:
    """A network ready for pure steps: its spec, config and the graph definitions of its two modes."""

    spec: registry.ModelSpec
    config: Any
    train_graph: nnx.GraphDef
    eval_graph: nnx.GraphDef


def model_config(config: TrainConfig):
    """The network config of a run: the preset on the data's (possibly cropped) grid."""
    dc = config.data
    overrides = dict(grid_shape=dc.box_shape, origin=dc.box_origin, voxel_size=dc.voxel_size)
    if config.mixed_precision:
        overrides["compute_dtype"] = "bfloat16"
    overrides |= _net_switches(config)
    return registry.make_config(config.model, config.preset, **overrides)


def build_model(spec: registry.ModelSpec, net_config, seed: int) -> tuple[Model, Any, Any]:
    """(Model, params, rest) of a freshly initialised network."""
    module = registry.init_model(spec, net_config, seed)
    module.train()
    train_graph, params, rest = nnx.split(module, nnx.Param, ...)
    module.eval()
    eval_graph = nnx.split(module, nnx.Param, ...)[0]
    return Model(spec, net_config, train_graph, eval_graph), params, rest


def make_optimizer(optim: OptimConfig, steps_per_epoch: int) -> optax.GradientTransformation:
    """AdamW (decay on every parameter, as torch.optim.AdamW over model.parameters()) with lr x decay per epoch."""
    schedule = optax.exponential_decay(optim.lr, steps_per_epoch, optim.lr_decay, staircase=True)
    adamw = optax.adamw(schedule, b1=optim.b1, b2=optim.b2, eps=optim.eps, weight_decay=optim.weight_decay)
    return optax.chain(optax.clip_by_global_norm(optim.clip_norm), adamw) if optim.clip_norm else adamw


def init_state(params, rest, tx: optax.GradientTransformation, seed: int) -> TrainState:
    """The state before step 0."""
    return TrainState(
        params=params, rest=rest, opt_state=tx.init(params), step=jnp.int32(0),
        key=jax.random.key_data(jax.random.key(seed + 1)), bad_step=jnp.int32(-1),
    )  # fmt: skip


def model_batch(batch: dict) -> dict:
    """The device part of a pipeline batch (see DEVICE_KEYS); keys absent from the batch are skipped."""
    return {k: batch[k] for k in DEVICE_KEYS if k in batch}


def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.asarray([jnp.isfinite(x).all() for x in jax.tree.leaves(tree)]))


def make_train_step(model: Model, tx: optax.GradientTransformation,
                    mesh: jax.sharding.Mesh | None = None) -> Callable[[TrainState, dict], tuple]:
    """A jitted ``step(state, batch) -> (state, metrics)`` (the state is donated).

    metrics: float32 scalars loss (the total objective), each loss term and grad_norm. With a ``mesh``
    (:func:`omega_jax.runtime.parallel.make_mesh`) the step is data-parallel: the batch is split over the devices, the
    state and metrics are replicated, and XLA adds the gradient all-reduce; the result is the one-device step's.
    """
    spec, net_config, graph = model.spec, model.config, model.train_graph

    def loss_fn(params, rest, batch, dropout_key):
        module = nnx.merge(graph, params, rest, copy=True)
        out = module(batch["points"], batch["point_mask"], batch["occupancy"], batch["point_labels"], aux=True,
                     dropout_key=dropout_key)  # fmt: skip
        total, terms = spec.loss(net_config, out, batch)
        return total, (terms, nnx.split(module, nnx.Param, ...)[2])

    shardings = {}
    if mesh is not None:
        rep = parallel.replicated(mesh)
        shardings = dict(in_shardings=(rep, parallel.leading(mesh)), out_shardings=(rep, rep))

    @functools.partial(jax.jit, donate_argnums=0, **shardings)
    def step(state: TrainState, batch: dict):
        key, dropout_key = jax.random.split(jax.random.wrap_key_data(state.key))
        (loss, (terms, rest)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, state.rest, batch, dropout_key
        )
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ok = jnp.isfinite(loss) & _all_finite(grads) & (state.bad_step < 0)
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)  # noqa: E731
        new = TrainState(
            params=keep(params, state.params), rest=keep(rest, state.rest), opt_state=keep(opt_state, state.opt_state),
            step=state.step + ok.astype(jnp.int32), key=jnp.where(ok, jax.random.key_data(key), state.key),
            bad_step=jnp.where(ok | (state.bad_step >= 0), state.bad_step, state.step),
        )  # fmt: skip
        out = {"loss": loss, "grad_norm": optax.tree.norm(grads), **terms}
        return new, jax.tree.map(lambda x: x.astype(jnp.float32), out)

    return step


def plain(state):
    """``state`` (an ``nnx.State``, or nested dicts of arrays already) as nested dicts of arrays.

    A jitted function flattens its arguments on every call: an ``nnx.State`` through Python pytree nodes (its
    mappings and ``Variable`` leaves), dicts in C++. For a network of hundreds of arrays the difference is a
    visible part of batch-1 inference latency on a small CPU host. ``nnx.merge`` takes either.
    """
    return nnx.to_pure_dict(state) if isinstance(state, nnx.State) else state


def make_eval_step(model: Model) -> Callable[[Any, Any, dict], tuple[jax.Array, jax.Array]]:
    """A jitted ``eval_step(params, rest, batch) -> (class ids uint8 (B, X, Y, Z), confusion int32 (C, C))``.

    Eval mode (running statistics, no dropout). params / rest: ``nnx.State`` or their :func:`plain` dicts (the
    same results; dicts dispatch faster). The confusion is against ``batch['label']`` (255 ignored) and is
    zeros when the batch has no labels (the test split).
    """
    num_classes = model.config.num_classes

    @jax.jit
    def eval_step(params, rest, batch):
        module = nnx.merge(model.eval_graph, params, rest)
        ids = registry.logits_to_ids(module(batch["points"], batch["point_mask"], batch["occupancy"]).logits)
        if "label" not in batch:
            return ids, jnp.zeros((num_classes, num_classes), jnp.int32)
        return ids, metrics.ssc_confusion(ids, batch["label"], num_classes=num_classes)

    return eval_step


def scores_row(scores: dict, label_config: kitti.LabelConfig) -> dict[str, float]:
    """Flat scores for logs from :func:`omega_jax.ssc.metrics.ssc_scores`: iou, precision, recall, miou and iou_<class>
    per class."""
    row = {k: float(scores[k]) for k in ("iou", "precision", "recall", "miou")}
    row |= {f"iou_{name}": float(v) for name, v in zip(label_config.class_names, scores["class_iou"])}
    return row


def steps_per_epoch(num_frames: int, batch_size: int) -> int:
    """Steps per epoch, num_frames // batch_size (batches run on across epochs, so the remainder starts the next
    one); an error when the split is smaller than one batch."""
    n = num_frames // batch_size
    if n == 0:
        raise ValueError(f"the training split has {num_frames} frames, fewer than batch_size={batch_size}")
    return n


def total_steps(config: TrainConfig, per_epoch: int) -> int:
    return min(config.max_steps or math.inf, config.epochs * per_epoch)
