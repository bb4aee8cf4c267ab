"""JAX's persistent compilation cache, as the command lines and the tests use it."""

from __future__ import annotations

import os

import jax

__all__ = ["cache_dir", "enable"]


def cache_dir() -> str:
    """The cache folder: ``$OMEGA_JAX_CACHE``, else ``~/.cache/omega_jax/jax``."""
    return os.environ.get("OMEGA_JAX_CACHE", os.path.expanduser("~/.cache/omega_jax/jax"))


def enable(path: str | None = None) -> str:
    """Store every program that took at least 0.5 s to compile in ``path`` (default :func:`cache_dir`), so a
    repeated run (a resume, ``--eval-only``, ``--predict``, the same rollout) loads it instead. Returns the folder."""
    path = path or cache_dir()
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path
