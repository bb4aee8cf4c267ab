"""Simulation benchmark: physics with controller (steps/s), depth camera and LiDAR (rays/s), compile times.

    python bench/sim_bench.py                                   # CPU-sized: 64 worlds
    python bench/sim_bench.py --worlds 64 1024 4096 --camera-worlds 1024 --json simulator.json   # GPU

Physics: ``jit(vmap(scan(simulator.step)))`` of ``--steps`` steps in ``--world`` (default ``dynamic``: 80 moving
obstacles + 20 rings), every world tracking its own ground S-curve from its start (controller, wheel model,
mover mocap update, clearance check and energy model inside every step). Steps/s = worlds x steps / median wall
time after compilation. Camera: one depth frame per world (``--width`` x ``--height`` rays, culled caster) from a
random pose; the real-time factor for a 10 Hz camera is frames/s / (10 x worlds).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from omega_jax.geometry import raycast
from omega_jax.runtime import machine
from omega_jax.sim import control, simulator, worlds


@dataclasses.dataclass(frozen=True)
class Args:
    worlds: tuple[int, ...] = (64,)
    """world counts for the physics benchmark"""
    camera_worlds: tuple[int, ...] = (64,)
    """world counts for the camera/LiDAR benchmark"""
    world: str = "dynamic"
    mode: str = "dynamic"
    steps: int = 200
    repeats: int = 3
    width: int = 64
    height: int = 40
    lidar_azimuth: int = 180
    lidar_elevation: int = 16
    lidar_sectors: tuple[int, ...] = (18, 1)
    """LiDAR azimuth sectors to compare (``Lidar.sectors``; 1 = every beam against every kept primitive)"""
    seed: int = 0
    json: Path | None = None


def _median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return statistics.median(times)




def _s_curves(starts: np.ndarray) -> control.Spline:
    """A 6 m ground S-curve (about 1 m/s) from every start (n, 3)."""
    offs = np.array([[k, 0.5 * s, 0.0] for k, s in zip(range(7), [0, 1, -1, 1, -1, 0, 0])])
    splines = [control.spline_through((p + offs).astype(np.float32), 1.0, np.ones(8, bool)) for p in starts]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *splines)


def bench_physics(s: simulator.Sim, n: int, args: Args) -> dict:
    layouts = simulator.sample_layouts(s, jax.random.key(args.seed), n)
    states = jax.jit(jax.vmap(lambda lay: simulator.reset(s, lay)))(layouts)
    splines = _s_curves(np.asarray(layouts.start))

    def run(state, spline):
        def body(st, _):
            return simulator.step(s, st, control.reference_at(spline, st.t)), None

        return jax.lax.scan(body, state, None, length=args.steps)[0]

    start = time.perf_counter()
    compiled = jax.jit(jax.vmap(run)).lower(states, splines).compile()
    compile_s = time.perf_counter() - start
    final = compiled(states, splines)
    seconds = _median_seconds(lambda: compiled(states, splines).t, args.repeats)
    return {
        "worlds": n, "steps": args.steps, "compile_s": round(compile_s, 2), "seconds": round(seconds, 4),
        "steps_per_s": round(n * args.steps / seconds), "nan_worlds": int(np.sum(np.asarray(final.nan))),
    }


def bench_sensor(s: simulator.Sim, sensor, n: int, args: Args) -> dict:
    layouts = simulator.sample_layouts(s, jax.random.key(args.seed + 1), n)
    states = jax.jit(jax.vmap(lambda lay: simulator.reset(s, lay)))(layouts)
    key_xy, key_yaw = jax.random.split(jax.random.key(args.seed + 2))
    half = jnp.asarray(s.cfg.world.half_extent)
    pos = jnp.concatenate([jax.random.uniform(key_xy, (n, 2), minval=-half, maxval=half), jnp.full((n, 1), 1.0)], -1)
    yaw = jax.random.uniform(key_yaw, (n,), maxval=2 * np.pi)
    rot = jax.vmap(lambda y: jnp.array([[jnp.cos(y), -jnp.sin(y), 0.0], [jnp.sin(y), jnp.cos(y), 0.0], [0.0, 0.0, 1.0]]))(yaw)

    def frame(state, p, r):
        return raycast.scan(sensor, simulator.scene(s, state), p, r).dist

    start = time.perf_counter()
    compiled = jax.jit(jax.vmap(frame)).lower(states, pos, rot).compile()
    compile_s = time.perf_counter() - start
    seconds = _median_seconds(lambda: compiled(states, pos, rot), args.repeats)
    rays = len(sensor.directions())
    return {
        "worlds": n, "rays_per_frame": rays, "compile_s": round(compile_s, 2), "seconds": round(seconds, 4),
        "rays_per_s": round(n * rays / seconds), "frames_per_s": round(n / seconds, 1),
        "realtime_factor_10hz": round(1.0 / (10 * seconds), 2),
    }


def main(args: Args) -> dict:
    cfg = simulator.SimConfig(world=worlds.world_config(args.world), mode=args.mode)
    s = simulator.make_sim(cfg)
    camera = raycast.DepthCamera(width=args.width, height=args.height)
    lidars = [raycast.Lidar(n_azimuth=args.lidar_azimuth, n_elevation=args.lidar_elevation, sectors=k)
              for k in args.lidar_sectors]
    result = {
        "date": datetime.date.today().isoformat(),
        "machine": machine.device_name(),
        "backend": jax.default_backend(), "jax": jax.__version__, "world": args.world, "mode": args.mode,
        "physics": [], "camera": [], "lidar": [],
    }
    for n in args.worlds:
        result["physics"].append(bench_physics(s, n, args))
        print("physics", result["physics"][-1], flush=True)
    for n in args.camera_worlds:
        result["camera"].append(bench_sensor(s, camera, n, args))
        print("camera", result["camera"][-1], flush=True)
        for lidar in lidars:
            result["lidar"].append({"sectors": lidar.sectors, **bench_sensor(s, lidar, n, args)})
            print("lidar", result["lidar"][-1], flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
