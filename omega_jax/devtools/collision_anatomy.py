"""Where the movers that hit the robot came from: the geometry of each mover collision of a closed-loop run.

Runs AGR-Planner without perception on ``dynamic`` layouts with ``rollout.py --protocol paper``'s loop (only what
the robot senses) and, for every trial that ends in a collision, takes the mover nearest the robot at the tick
the trial ended (the one it touched) and reports, at that tick and ``--before`` s earlier:

- the mover's bearing from the robot's heading (deg, -180..180; 0 straight ahead, the camera sees within half its
  horizontal field of view, 43.5 deg for the D435i) and its distance (m, centre to centre);
- the robot's speed and the mover's (m/s), and the speed at which they closed in (m/s, positive: approaching);
- whether the robot was in the air.

A mover far outside the field of view ``--before`` s earlier and ahead at contact means the robot turned onto
something it could not have seen. Usage: ``python -m omega_jax.devtools.collision_anatomy --worlds 8 --seed 7
[--source tracker|oracle] [--json PATH]``; the layouts are those of ``--seed`` (7: validation layouts, not the
protocol's 0).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from omega_jax.evaluation import protocol
from omega_jax.loop import closed_loop, state
from omega_jax.sim import worlds

__all__ = ["Args", "heading", "bearing_deg", "collision_geometry", "main"]


@dataclasses.dataclass(frozen=True)
class Args:
    worlds: int = 8  # dynamic layouts
    seed: int = 7  # layouts of this protocol seed (7: validation layouts)
    source: str = "tracker"  # the loop's mover source: "tracker" (the robot's) or "oracle" (the simulator's)
    before: float = 1.0  # s before the collision at which the mover's bearing is also reported
    json: Path | None = None  # write the rows here


def heading(quat: np.ndarray) -> np.ndarray:
    """Yaw (rad) of unit quaternions (..., 4) (w, x, y, z): the heading of the body x axis in the world's x-y plane."""
    w, x, y, z = np.moveaxis(np.asarray(quat, np.float64), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def bearing_deg(robot_xy: np.ndarray, yaw: np.ndarray, point_xy: np.ndarray) -> np.ndarray:
    """Bearing (deg, in [-180, 180)) of ``point_xy`` (..., 2) seen from ``robot_xy`` (..., 2) heading ``yaw`` (...) rad,
    counter-clockwise positive."""
    rel = np.asarray(point_xy, np.float64) - robot_xy
    b = np.degrees(np.arctan2(rel[..., 1], rel[..., 0]) - yaw)
    return (b + 180.0) % 360.0 - 180.0


def collision_geometry(world: worlds.WorldConfig, layouts: worlds.Layout, pos: np.ndarray, quat: np.ndarray,
                       outcome: np.ndarray, tick_dt: float, before: float, airborne: float) -> list[dict]:
    """One row per world of a run whose outcome is a collision: the nearest mover at the tick it ended and ``before`` s
    earlier. pos (T, W, 3), quat (T, W, 4), outcome (T, W) as ``closed_loop.ClosedLoop.run``'s trace; the robot is
    airborne above ``airborne`` m (``closed_loop.airborne_height``)."""
    rows = []
    back = max(1, round(before / tick_dt))
    for w in range(outcome.shape[1]):
        ended = np.flatnonzero(outcome[:, w] != state.RUNNING)
        if not len(ended) or outcome[ended[0], w] != state.COLLISION:
            continue
        k, k0 = int(ended[0]), max(int(ended[0]) - back, 0)
        layout = jax.tree.map(lambda a, w=w: a[w], layouts)
        xy, vel = (np.asarray(a)[:, :2] for a in worlds.mover_state(world, layout, jnp.asarray((k + 1) * tick_dt)))
        xy0 = np.asarray(worlds.mover_state(world, layout, jnp.asarray((k0 + 1) * tick_dt))[0])[:, :2]
        p, p0 = pos[k, w], pos[k0, w]
        j = int(np.argmin(np.linalg.norm(xy - p[:2], axis=1)))
        v = (pos[k, w] - pos[max(k - 1, 0), w])[:2] / tick_dt
        rel = xy[j] - p[:2]
        closing = -(rel / max(np.linalg.norm(rel), 1e-9)) @ (vel[j] - v)
        rows.append({
            "world": w, "t": round((k + 1) * tick_dt, 2),
            "bearing_deg": round(float(bearing_deg(p[:2], heading(quat[k, w]), xy[j])), 1),
            "distance": round(float(np.linalg.norm(rel)), 2),
            "bearing_before_deg": round(float(bearing_deg(p0[:2], heading(quat[k0, w]), xy0[j])), 1),
            "distance_before": round(float(np.linalg.norm(xy0[j] - p0[:2])), 2),
            "robot_speed": round(float(np.linalg.norm(v)), 2), "mover_speed": round(float(np.linalg.norm(vel[j])), 2),
            "closing_speed": round(float(closing), 2), "airborne": bool(p[2] > airborne),
        })
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    args = tyro.cli(Args, args=argv)
    proto = protocol.parse_args(["--protocol", "paper", "--loop.movers.source", args.source])
    cfg = protocol.loop_config(proto, "dynamic", "agr", None)
    loop = closed_loop.ClosedLoop(cfg)
    seeds = [args.seed * 1_000_000 + protocol.KIND_SEED["dynamic"] + i for i in range(args.worlds)]
    layouts = protocol._layouts(loop.sim, seeds)
    _, trace = loop.run(layouts)
    rows = collision_geometry(cfg.sim.world, layouts, np.asarray(trace.pos), np.asarray(trace.quat),
                              np.asarray(trace.outcome), cfg.tick_dt, args.before,
                              closed_loop.airborne_height(cfg))
    half = cfg.sensing.sensor.hfov_deg / 2 if hasattr(cfg.sensing.sensor, "hfov_deg") else 180.0
    outside = sum(abs(r["bearing_before_deg"]) > half for r in rows)
    for r in rows:
        print(r)
    print(f"{len(rows)} mover collisions of {args.worlds} trials; {outside} with the mover outside the sensor's "
          f"{2 * half:.0f}-degree view {args.before} s before; airborne at contact: {sum(r['airborne'] for r in rows)}")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
