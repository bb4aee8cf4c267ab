"""Device meshes and shardings: data-parallel training and world-parallel rollouts over several devices.

One axis of devices in both uses. Training (:mod:`omega_jax.ssc.trainer`) shards the batch over it and replicates
the train state; ``jax.jit`` with these shardings lets XLA's SPMD partitioner split the step, so batch statistics
and loss normalisers are global and a step equals the one-device step up to floating-point reduction order.
Rollouts (:mod:`omega_jax.loop.closed_loop`) shard the worlds over it with ``jax.shard_map``: worlds never read each
other, so each device runs the per-world program on its own worlds; results equal the one-device run up to
float32 rounding (XLA may round a world differently in a batch of another size), which a long closed-loop run
can amplify.

Several hosts: call :func:`initialize` (``jax.distributed.initialize``) in every process before anything else
touches jax; ``jax.devices()`` then lists every host's devices and the same code runs unchanged. Every process
loads the whole global batch and :func:`shard_leading` keeps only the rows of its own devices.
"""

from __future__ import annotations

from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["AXIS", "initialize", "make_mesh", "leading", "replicated", "shard_leading", "replicate", "pad_leading",
           "shard_map"]

AXIS = "data"
"""The mesh axis that batches (training) and worlds (rollouts) are split over."""


def initialize(**kwargs) -> None:
    """Starts multi-host JAX (``jax.distributed.initialize(**kwargs)``; on Slurm, Open MPI or Cloud TPU the
    coordinator and process ids are found from the environment). Call once per process, before any other jax call."""
    jax.distributed.initialize(**kwargs)


def make_mesh(num_devices: int | None = None) -> Mesh:
    """A one-axis (:data:`AXIS`) mesh of the first ``num_devices`` devices (None: all of them, every host's)."""
    devices = jax.devices()
    if num_devices is None:
        num_devices = len(devices)
    if not 1 <= num_devices <= len(devices):
        raise ValueError(f"--devices {num_devices}: choose 1 to {len(devices)} (the {jax.default_backend()} "
                         f"devices visible)")  # fmt: skip
    return Mesh(np.asarray(devices[:num_devices]), (AXIS,))


def leading(mesh: Mesh) -> NamedSharding:
    """Arrays split along their leading axis over the mesh."""
    return NamedSharding(mesh, PartitionSpec(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """Arrays copied whole to every device of the mesh."""
    return NamedSharding(mesh, PartitionSpec())


def _check_divisible(tree, mesh: Mesh, what: str) -> None:
    n = mesh.size
    for x in jax.tree.leaves(tree):
        if np.ndim(x) == 0 or np.shape(x)[0] % n:
            raise ValueError(f"{what}: leading axis {np.shape(x)[:1] or '(scalar)'} does not split over {n} devices; "
                             f"use a multiple of {n} or fewer devices")  # fmt: skip


def shard_leading(tree, mesh: Mesh, what: str = "batch"):
    """Global arrays split along the leading axis (which must divide by the device count) from host arrays.

    Each process fills only its own devices' rows from its copy, so with several hosts every process passes the
    same global values."""
    _check_divisible(tree, mesh, what)
    sharding = leading(mesh)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(put, tree)


def replicate(tree, mesh: Mesh):
    """The pytree copied to every device of the mesh."""
    return jax.device_put(tree, replicated(mesh))


def pad_leading(tree, multiple: int):
    """The pytree with its leading axis padded to a multiple of ``multiple`` by repeating the last row.

    Rollouts pad the worlds so they split over the devices; the repeated worlds are dropped afterwards."""
    extra = -jax.tree.leaves(tree)[0].shape[0] % multiple
    return jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], extra, 0)]), tree) if extra else tree


@flax.struct.dataclass
class _Empty:
    """A zero-sized array's place in a pytree (no leaves)."""

    shape: tuple = flax.struct.field(pytree_node=False)
    dtype: Any = flax.struct.field(pytree_node=False)


def shard_map(fn: Callable, mesh: Mesh, in_specs: tuple, out_specs) -> Callable:
    """``jax.shard_map`` of a function without collectives (so no check of what varies by device).

    in_specs: one ``PartitionSpec(AXIS)`` (split on the leading axis) or ``PartitionSpec()`` (whole) per
    positional argument. Zero-sized arrays among the arguments (MJX's unused fields) go in as shapes and are
    rebuilt inside: as operands of the manual computation they crash the XLA CPU compiler (jax 0.11.2, Shardy).
    ``fn`` must take every array it reads as an argument; arrays it closes over become operands too."""
    is_empty = lambda x: isinstance(x, _Empty)  # noqa: E731

    def local(x, spec):
        if not is_empty(x):
            return x
        shape = (x.shape[0] // mesh.size, *x.shape[1:]) if spec == PartitionSpec(AXIS) else x.shape
        return jnp.zeros(shape, x.dtype)

    def body(*args):
        return fn(*(jax.tree.map(lambda x: local(x, spec), a, is_leaf=is_empty) for a, spec in zip(args, in_specs)))

    mapped = jax.shard_map(body, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)

    def call(*args):
        return mapped(*jax.tree.map(lambda x: _Empty(x.shape, x.dtype) if x.size == 0 else x, args))

    return call
