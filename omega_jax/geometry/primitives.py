"""Obstacle primitives in world frame and their exact signed distances (our own collision check).

A :class:`Scene` holds one :class:`Prims` group per MuJoCo geom type, with MuJoCo's ``geom_size`` convention
(box: half extents; capsule: radius, half-length; cylinder: radius, half-height; plane: half extents, 0 = infinite).
The local z axis of ``rot`` is the capsule/cylinder axis and the plane normal. Groups can be empty.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

__all__ = ["KINDS", "SOLIDS", "Prims", "Scene", "bounding_radius", "signed_distances", "clearance", "voxel_class"]

KINDS = ("plane", "box", "capsule", "cylinder")
SOLIDS = ("box", "capsule", "cylinder")


@flax.struct.dataclass
class Prims:
    """n primitives of one type: pos (n, 3) m, rot (n, 3, 3) local-to-world, size (n, 3), cls (n,) int32 semantic
    class, valid (n,) bool (False for culled padding)."""

    pos: jax.Array
    rot: jax.Array
    size: jax.Array
    cls: jax.Array
    valid: jax.Array

    @property
    def count(self) -> int:
        return self.pos.shape[-2]

    def take(self, idx: jax.Array, valid: jax.Array) -> "Prims":
        """The primitives at ``idx`` (k,), with ``valid`` (k,) and-ed into their own flags."""
        return Prims(self.pos[idx], self.rot[idx], self.size[idx], self.cls[idx], self.valid[idx] & valid)


@flax.struct.dataclass
class Scene:
    """All primitives of one world, one :class:`Prims` per kind in :data:`KINDS`."""

    plane: Prims
    box: Prims
    capsule: Prims
    cylinder: Prims

    def groups(self, kinds=KINDS):
        """(kind, Prims) pairs of the non-empty groups among ``kinds``."""
        return [(k, getattr(self, k)) for k in kinds if getattr(self, k).count > 0]


def bounding_radius(kind: str, size: jax.Array) -> jax.Array:
    """(n,) radius of a sphere about ``pos`` that contains each primitive (planes: their half diagonal)."""
    if kind == "box":
        return jnp.linalg.norm(size, axis=-1)
    if kind == "capsule":
        return size[..., 0] + size[..., 1]
    if kind == "cylinder":
        return jnp.hypot(size[..., 0], size[..., 1])
    return jnp.where(size[..., 0] > 0, jnp.hypot(size[..., 0], size[..., 1]), jnp.inf)


def _local(prims: Prims, p: jax.Array) -> jax.Array:
    """(n, 3) point p (3,) in each primitive's frame."""
    return jnp.einsum("nji,nj->ni", prims.rot, p - prims.pos)


def _norm(x):
    """Euclidean norm over the last axis whose gradient is 0, not NaN, at the origin (so SDF normals exist
    everywhere, inside primitives included)."""
    sq = jnp.sum(x * x, axis=-1)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


def _sd_box(q, size):
    d = jnp.abs(q) - size
    return _norm(jnp.maximum(d, 0.0)) + jnp.minimum(jnp.max(d, axis=-1), 0.0)


def _sd_capsule(q, size):
    z = jnp.clip(q[:, 2], -size[:, 1], size[:, 1])
    return _norm(q - jnp.stack([jnp.zeros_like(z), jnp.zeros_like(z), z], -1)) - size[:, 0]


def _sd_cylinder(q, size):
    d = jnp.stack([_norm(q[:, :2]) - size[:, 0], jnp.abs(q[:, 2]) - size[:, 1]], -1)
    return _norm(jnp.maximum(d, 0.0)) + jnp.minimum(jnp.max(d, axis=-1), 0.0)


_SD = {"box": _sd_box, "capsule": _sd_capsule, "cylinder": _sd_cylinder}


def signed_distances(kind: str, prims: Prims, p: jax.Array) -> jax.Array:
    """(n,) exact signed distance (m, negative inside) from point p (3,) to each primitive; +inf where invalid."""
    return jnp.where(prims.valid, _SD[kind](_local(prims, p), prims.size), jnp.inf)


def clearance(scene: Scene, p: jax.Array, radius: float) -> tuple[jax.Array, jax.Array]:
    """Signed clearance of a sphere (centre p (3,), radius m) to the solid obstacles (planes excluded).

    Returns (distance (), semantic class () of the nearest obstacle); distance < 0 means collision.
    """
    dists, classes = [], []
    for kind, prims in scene.groups(SOLIDS):
        dists.append(signed_distances(kind, prims, p))
        classes.append(prims.cls)
    if not dists:
        return jnp.asarray(jnp.inf), jnp.asarray(0, jnp.int32)
    d, c = jnp.concatenate(dists), jnp.concatenate(classes)
    i = jnp.argmin(d)
    return d[i] - radius, c[i]


def voxel_class(scene: Scene, p: jax.Array, half: float, axes: jax.Array) -> jax.Array:
    """() int32: the class of the nearest solid obstacle when the cube of centre p (3,) m, half size ``half`` m and
    axes the columns of ``axes`` (3, 3) meets it, else 0: the voxel rule of generated labels. A cube meets a
    surface of normal n at signed distance d from its centre iff d <= half |axes^T n|_1, exact for flat faces and
    close for curved ones (n is the gradient of the distance)."""
    (d, cls), grad = jax.value_and_grad(lambda q: clearance(scene, q, 0.0), has_aux=True)(p)
    return jnp.where(d <= half * jnp.sum(jnp.abs(axes.T @ grad)), cls, 0).astype(jnp.int32)
