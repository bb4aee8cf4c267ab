"""Closed-loop evaluation of OMEGA and its baselines in the simulated worlds: ``python rollout.py [--protocol paper]``.

The default run is small (2 layouts of the ``static`` and ``dynamic`` kinds, OMEGA and AGR-Planner without
perception; the 360-degree LiDAR and the simulator's mover states) and prints the results table; ``--protocol
paper`` is the paper's 200 trials with the four methods of its ablation and the oracle bounds, with only what the
robot senses (the forward depth camera with noise, movers tracked from its returns, reference latencies). ``python rollout.py --help`` lists the options, the closed loop's whole configuration among them
(``--loop.batching.plan-pool 128``, ``--loop.sim.mode kinematic``, ...). The package does the work
(:mod:`omega_jax.evaluation.protocol`); this file only reads the command line.
"""

from __future__ import annotations

import os
import sys

# Videos render offscreen; mujoco picks its GL back end when first imported, and GLFW needs a display.
os.environ.setdefault("MUJOCO_GL", "egl")

from omega_jax.evaluation import protocol  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    # tyro reports a config's own check (e.g. --loop.safety.evade-height -1) and exits with status 2.
    return protocol.run(protocol.parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
