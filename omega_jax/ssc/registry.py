"""The completion networks behind one contract, so that training, evaluation and the closed loop take any of them.

A network module is an ``nnx.Module`` built as ``cls(config, rngs=...)`` from a frozen config dataclass with
``grid_shape``, ``origin``, ``voxel_size`` and ``num_classes`` fields, and called as
``model(points, point_mask, occupancy, point_labels=None, *, aux=False, dropout_key=None)`` on a batch of the data
pipeline; it returns a NamedTuple whose ``logits`` are float32 (B, X, Y, Z, num_classes) and whose other fields
are the train-only outputs its ``loss`` reads. ``ModelSpec`` names the presets and the loss of each network.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from omega_jax.ssc import lmscnet, losses, occmamba, sconet

__all__ = ["ModelSpec", "MODELS", "get_spec", "make_config", "init_model", "param_count", "logits_to_ids", "occmamba_batch_loss"]


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """One network: its module class, named config presets and training objective.

    loss(config, output, batch) -> (total, {term: value}), on the module's training output (``aux=True``).
    """

    name: str
    module: type[nnx.Module]
    presets: Mapping[str, Callable[..., Any]]
    loss: Callable[[Any, Any, Mapping[str, jax.Array]], tuple[jax.Array, dict[str, jax.Array]]]


def occmamba_batch_loss(config: occmamba.OccMambaConfig, out: occmamba.OccMambaOutput, batch) -> tuple[jax.Array, dict]:
    """``losses.occmamba_loss`` on a batch with label (B, X, Y, Z) and label_1_{2,4,8}; aux terms where present."""
    completion = [
        (logits, losses.completion_target(batch[f"label_1_{f}"]))
        for logits, f in zip(out.completion, occmamba.SEMANTIC_SCALES[1:])
    ]
    return losses.occmamba_loss(out.logits, batch["label"], out.semantic, completion)


def _ssc_rs(**overrides) -> occmamba.OccMambaConfig:
    """SSC-RS: OccMamba without its six Mamba layers (the paper's strongest LiDAR baseline)."""
    return occmamba.paper(**({"sem_mamba": False, "geo_mamba": False} | overrides))


def _ssc_rs_tiny(**overrides) -> occmamba.OccMambaConfig:
    return occmamba.tiny(**({"sem_mamba": False, "geo_mamba": False} | overrides))


MODELS: dict[str, ModelSpec] = {
    "occmamba": ModelSpec("occmamba", occmamba.OccMamba, occmamba.PRESETS, occmamba_batch_loss),
    "ssc_rs": ModelSpec("ssc_rs", occmamba.OccMamba, {"paper": _ssc_rs, "tiny": _ssc_rs_tiny}, occmamba_batch_loss),
    "lmscnet": ModelSpec("lmscnet", lmscnet.LMSCNet, lmscnet.PRESETS, lmscnet.loss),
    "sconet": ModelSpec("sconet", sconet.SCONet, sconet.PRESETS, sconet.loss),
}


def get_spec(name: str) -> ModelSpec:
    """The registered network ``name``; a clear error lists the others."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}")
    return MODELS[name]


def make_config(name: str, preset: str, **overrides):
    """The config of network ``name`` at ``preset`` with field overrides (e.g. grid_shape, origin)."""
    spec = get_spec(name)
    if preset not in spec.presets:
        raise ValueError(f"model {name!r} has no preset {preset!r}; choose one of {sorted(spec.presets)}")
    return spec.presets[preset](**overrides)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _init_state(module: type[nnx.Module], config, key: jax.Array) -> nnx.State:
    return nnx.state(module(config, rngs=nnx.Rngs(key)))


def init_model(spec: ModelSpec, config, seed: int | jax.Array = 0) -> nnx.Module:
    """``spec.module(config, rngs=nnx.Rngs(key))`` with every initialiser in one jitted program (one compile,
    cached, instead of one per parameter shape). seed: an int (drawn with the ``rbg`` generator) or a PRNG key.

    rbg rather than the default threefry: a network's hundreds of initialisers compile much faster with it, and
    initial weights need no cross-backend stream.
    """
    graphdef = nnx.graphdef(nnx.eval_shape(lambda: spec.module(config, rngs=nnx.Rngs(0))))
    key = jax.random.key(seed, impl="rbg") if isinstance(seed, int) else seed
    return nnx.merge(graphdef, _init_state(spec.module, config, key))


def param_count(spec: ModelSpec, config) -> int:
    """Trainable parameters of ``spec.module(config)``, counted abstractly (no memory)."""
    return occmamba.param_count(nnx.eval_shape(lambda: spec.module(config, rngs=nnx.Rngs(0))))


def logits_to_ids(logits: jax.Array) -> jax.Array:
    """uint8 class ids (argmax over the last axis) of float logits (..., num_classes)."""
    return jnp.argmax(logits, axis=-1).astype(jnp.uint8)
