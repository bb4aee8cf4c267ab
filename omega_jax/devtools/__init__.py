"""Developer tools, never imported by the runtime: kernel profiles."""

__all__ = [
    "kernel_profile",
]
