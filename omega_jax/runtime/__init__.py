"""Running the programs: device meshes, the persistent compilation cache, the machine facts results depend on and
atomic file writes.
"""

from omega_jax.runtime.compile_cache import cache_dir, enable
from omega_jax.runtime.files import write_atomic
from omega_jax.runtime.machine import cpu_isa, cpu_model, device_name, git_commit, machine_info, xla_max_isa
from omega_jax.runtime.parallel import (
    AXIS,
    initialize,
    leading,
    make_mesh,
    pad_leading,
    replicate,
    replicated,
    shard_leading,
    shard_map,
)

__all__ = [
    "compile_cache", "files", "machine", "parallel", "AXIS", "cache_dir", "cpu_isa", "cpu_model", "device_name", "enable",
    "git_commit", "initialize", "leading", "machine_info", "make_mesh", "pad_leading", "replicate", "replicated",
    "shard_leading", "shard_map", "write_atomic", "xla_max_isa",
]
