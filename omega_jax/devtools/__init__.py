"""Developer tools, never imported by the runtime: kernel profiles and seeded benchmark problems."""

__all__ = [
    "kernel_profile", "planner_scenarios",
]
