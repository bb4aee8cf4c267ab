"""Tracking quality of :mod:`omega_jax.mapping.tracker` in the closed loop, against the simulator's true movers.

Runs the closed loop (AGR-Planner, no perception) on the paper protocol's ``dynamic`` layouts (seeds
``100000 + i``, as :func:`omega_jax.evaluation.protocol.run_kind` draws them) tick by tick, and beside it a shadow
tracker: per tick the same LiDAR scan the loop takes goes through :func:`tracker.track_scan` with its own local map
(integrated exactly as the loop's ``_sense`` does with the tracker's ``mark``). With ``--drive tracker`` the loop
itself uses the tracker, so the shadow is the loop's own tracker (same map, same scans); with ``--drive oracle``
the robot drives on the oracle's mover states and the shadow tracker is measured along that path.

Per tick and world (until the world's outcome), with the true movers from :func:`worlds.mover_state`:

- a mover is *in view* when at least ``--min-returns`` mover-class returns in the tracker's height band lie on it
  and its centre is within ``--near`` m of the robot;
- confirmed tracks are matched to true movers greedily by distance (closest pair first, at most 1 m);
- recall: in-view movers with a matched track / in-view movers; position error (m) and velocity error (m/s) of the
  matches; false tracks: reported tracks matched to no mover (and those within 1.5 m of a mover's centre: a second
  track on a mover, or one on a mover farther than the matching gate);
- latency: per sighting episode (a mover's first in-view tick after 1 s out of view), s until a matched track, and
  the share of episodes never tracked while in view;
- close movers: movers whose surface is within ``--close`` m of the robot's hull, and whether they were tracked
  then;
- why mover returns are not candidates: of the in-band mover-class returns within ``--near`` m, the share outside
  the map, in a never-observed voxel, in a voxel not believed free, next to an occupied voxel, and candidate.

Usage: ``python -m omega_jax.devtools.tracker_quality --worlds 4 --time 20 [--drive oracle] [--set gate=1.5 ...]``.
Prints a table; ``--json PATH`` writes the numbers.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.evaluation import protocol
from omega_jax.geometry import raycast
from omega_jax.loop import closed_loop
from omega_jax.loop.state import COLLISION, RUNNING
from omega_jax.mapping import local_map, tracker
from omega_jax.sim import simulator, worlds

__all__ = ["loop_config", "main", "run"]


def loop_config(drive: str, time_limit: float, tcfg: tracker.TrackerConfig):
    """The protocol's dynamic-world loop config for AGR-Planner without perception, one tick per chunk."""
    args = protocol.ProtocolConfig(protocol="paper", perception="none")
    cfg = protocol.loop_config(args, "dynamic", "agr", "network")
    movers = dataclasses.replace(cfg.movers, source=drive, tracker=tcfg)
    batching = dataclasses.replace(cfg.batching, chunk_ticks=1)
    return dataclasses.replace(cfg, movers=movers, batching=batching, time_limit=time_limit)


def _shadow_fn(cfg, s, tcfg: tracker.TrackerConfig):
    """One world's tick of the shadow tracker and the per-return diagnostics (before the loop's tick)."""
    mover_cls = worlds.CLASS_NAMES.index("mover")
    radius = cfg.sim.world.mover_radius
    shape = np.asarray(cfg.map.shape)

    def one(ws, tracks, m):
        pos, rot, _, _ = simulator.robot_pose(ws.sim.data)
        cloud = raycast.scan(cfg.sensing.sensor, simulator.scene(s, ws.sim), pos, rot)
        pts = pos + cloud.points @ rot.T
        obstacle = cloud.hit & (pts[:, 2] >= cfg.sensing.ground_cut)
        dist = jnp.where(obstacle, cloud.dist, jnp.inf)
        m = local_map.recenter(cfg.map, m, pos.at[2].set(0.0))
        sensor = pos + rot @ jnp.asarray(cfg.sensing.sensor.offset, pos.dtype)
        t = ws.sim.t
        # Why returns are (not) candidates, from the map before this scan.
        ijk = jnp.floor((pts - m.origin) / cfg.map.resolution).astype(jnp.int32)
        inside = jnp.all((ijk >= 0) & (ijk < shape), -1)
        flat = jnp.ravel_multi_index(tuple(jnp.moveaxis(ijk, -1, 0)), cfg.map.shape, mode="clip")
        lo, ob = m.logodds.ravel()[flat], m.observed.ravel()[flat]
        explained = tracker.explained_by_map(cfg.map, m, pts)
        cand = tracker.candidates(tcfg, pts, cloud.hit, explained)
        band = cloud.hit & (pts[:, 2] >= tcfg.z_band[0]) & (pts[:, 2] <= tcfg.z_band[1])
        cause = jnp.where(~inside, 0, jnp.where(~ob, 1, jnp.where(lo >= 0, 2, jnp.where(explained, 3, 4))))
        tracks, det, mark = tracker.track_scan(tcfg, cfg.map, tracks, m, pts, cloud.hit, sensor, t)
        m = local_map.integrate_cloud(cfg.map, m, pos, rot, cfg.sensing.sensor.offset,
                                      jnp.asarray(cfg.sensing.sensor.directions(), jnp.float32), dist, mark)
        # Per true mover: returns on it (in band), and per mover return the cause.
        mxy, mvel = worlds.mover_state(cfg.sim.world, ws.sim.layout, t)
        on = band & (cloud.cls == mover_cls)
        d = jnp.linalg.norm(pts[None, :, :2] - mxy[:, None, :2], axis=-1)  # (M, R)
        owner = jnp.argmin(d, 0)
        on &= jnp.min(d, 0) < radius + 0.1
        returns = jnp.zeros(mxy.shape[0], jnp.int32).at[owner].add(on.astype(jnp.int32))
        near = jnp.linalg.norm(pts[:, :2] - pos[:2], axis=-1)
        causes = jnp.zeros((mxy.shape[0], 5), jnp.int32).at[owner, cause].add(on.astype(jnp.int32))
        static_cand = jnp.sum(cand & (cloud.cls != mover_cls) & (near < 3.0))
        xy, vel, valid = tracker.predicted(tcfg, tracks, t)
        return tracks, m, {"pos": pos, "t": t, "mxy": mxy[:, :2], "mvel": mvel[:, :2], "returns": returns, "causes": causes,
                               "txy": xy, "tvel": vel, "tvalid": valid, "tsurface": tracks.surface, "dxy": det.xy, "dvalid": det.valid, "static_cand": static_cand}

    return jax.jit(jax.vmap(one))


def _match(txy, tvalid, mxy, gate=1.0):
    """Greedy closest-pair matching of valid tracks (K, 2) to movers (M, 2): (M,) track index or -1."""
    d = np.linalg.norm(txy[:, None] - mxy[None], axis=-1)
    d[~tvalid] = np.inf
    d[d > gate] = np.inf
    out = np.full(mxy.shape[0], -1)
    for _ in range(int(tvalid.sum())):
        k, j = np.unravel_index(np.argmin(d), d.shape)
        if not np.isfinite(d[k, j]):
            break
        out[j] = k
        d[k, :] = np.inf
        d[:, j] = np.inf
    return out


def run(worlds_n: int = 4, time_limit: float = 20.0, drive: str = "tracker", tcfg: tracker.TrackerConfig | None = None,
        seed0: int = protocol.KIND_SEED["dynamic"], near: float = 3.0, close: float = 0.5, min_returns: int = 5,
        verbose: bool = True, surface_shares: tuple[float, ...] = ()) -> dict:
    """The measurements of the module docstring over ``worlds_n`` layouts (seeds ``seed0 + i``). For each of
    ``surface_shares`` (fractions) also recall, close movers tracked and false tracks per tick had the reported
    tracks been limited to those with running surface share at most it (``res["by_surface_share"]``)."""
    tcfg = tracker.TrackerConfig() if tcfg is None else tcfg
    cfg = loop_config(drive, time_limit, tcfg)
    loop = closed_loop.ClosedLoop(cfg)
    seeds = [seed0 + i for i in range(worlds_n)]
    layouts = protocol._layouts(loop.sim, seeds)
    ws = loop.init(layouts)
    shadow = _shadow_fn(cfg, loop.sim, tcfg)
    tracks = jax.tree.map(lambda a: jnp.stack([a] * worlds_n), tracker.init_tracks(tcfg))
    maps = ws.map
    contact = cfg.sim.world.mover_radius + cfg.sim.robot.hull_radius
    acc = {"view": 0, "hit": 0, "detected": 0, "miss_few_candidates": 0, "miss_crowded": 0, "miss_detected": 0, "miss_other": 0, "pos_err": [], "vel_err": [], "false": 0, "false_near": 0, "ticks": 0, "causes": np.zeros(5, np.int64), "close": 0,
               "close_tracked": 0, "static_cand": 0, "episodes": 0, "never": 0, "latency": [], "collisions_mover": 0}
    history = [[] for _ in range(worlds_n)]  # per world, per tick: (mover clearance (M,), match (M,), txy, tvel)
    acc["collisions"] = []
    by_share = {v: {"hit": 0, "close_tracked": 0, "false": 0} for v in surface_shares}
    last_seen = np.full((worlds_n, cfg.sim.world.n_movers), -np.inf)
    episode = np.full((worlds_n, cfg.sim.world.n_movers), np.nan)  # start time of an open, untracked episode
    start = time.perf_counter()
    for k in range(cfg.num_ticks):
        running = np.asarray(ws.outcome) == RUNNING
        if not running.any():
            break
        tracks, maps, o = shadow(ws, tracks, maps)
        ws, _ = loop.chunk(ws, k)
        o = jax.tree.map(np.asarray, o)
        outcome_now = np.asarray(ws.outcome)
        for w in np.flatnonzero(running):
            t = float(o["t"][w])
            dist = np.linalg.norm(o["mxy"][w] - o["pos"][w, :2], axis=-1)
            view = (o["returns"][w] >= min_returns) & (dist <= near)
            match = _match(o["txy"][w], o["tvalid"][w], o["mxy"][w])
            acc["ticks"] += 1
            acc["view"] += int(view.sum())
            ok = view & (match >= 0)
            dd = np.linalg.norm(o["dxy"][w][:, None] - o["mxy"][w][None], axis=-1)
            detected = np.any(o["dvalid"][w][:, None] & (dd < 0.5), axis=0)
            acc["detected"] += int((view & detected).sum())
            miss = view & (match < 0)
            mm = np.linalg.norm(o["mxy"][w][:, None] - o["mxy"][w][None], axis=-1) + 1e3 * np.eye(len(dist))
            crowded = mm.min(1) < 1.0
            few = o["causes"][w][:, 4] < tcfg.min_points
            acc["miss_few_candidates"] += int((miss & few).sum())
            acc["miss_crowded"] += int((miss & ~few & crowded).sum())
            acc["miss_detected"] += int((miss & detected).sum())
            acc["miss_other"] += int((miss & ~few & ~crowded & ~detected).sum())
            acc["hit"] += int(ok.sum())
            kk = match[ok]
            acc["pos_err"] += list(np.linalg.norm(o["txy"][w][kk] - o["mxy"][w][ok], axis=-1))
            acc["vel_err"] += list(np.linalg.norm(o["tvel"][w][kk] - o["mvel"][w][ok], axis=-1))
            acc["false"] += int(o["tvalid"][w].sum() - (match >= 0).sum())
            unmatched = o["tvalid"][w].copy()
            unmatched[match[match >= 0]] = False
            to_mover = np.linalg.norm(o["txy"][w][unmatched][:, None] - o["mxy"][w][None], axis=-1).min(1, initial=np.inf)
            acc["false_near"] += int(np.sum(to_mover <= 1.5))
            acc["causes"] += o["causes"][w][dist <= near].sum(0)
            acc["static_cand"] += int(o["static_cand"][w])
            cl = dist - contact <= close
            acc["close"] += int(cl.sum())
            acc["close_tracked"] += int((cl & (match >= 0)).sum())
            for v, b in by_share.items():
                tv = o["tvalid"][w] & (o["tsurface"][w] <= v)
                mv = _match(o["txy"][w], tv, o["mxy"][w])
                b["hit"] += int((view & (mv >= 0)).sum())
                b["close_tracked"] += int((cl & (mv >= 0)).sum())
                b["false"] += int(tv.sum() - (mv >= 0).sum())
            # Episodes: a mover in view after >= 1 s out of view opens one; it closes when tracked.
            new = view & (t - last_seen[w] > 1.0)
            acc["episodes"] += int(new.sum())
            episode[w][new] = t
            done = ~np.isnan(episode[w]) & (match >= 0) & view
            acc["latency"] += list(t - episode[w][done])
            episode[w][done] = np.nan
            lost = ~np.isnan(episode[w]) & ~view & (t - last_seen[w] > 1.0)
            acc["never"] += int(lost.sum())
            episode[w][lost] = np.nan
            last_seen[w][view] = t
            history[w] = (history[w] + [(dist - contact, match, view, o)])[-10:]
            if outcome_now[w] == COLLISION:
                j = int(np.argmin(dist))
                rec = {"seed": seeds[w], "t": t, "mover_clearance": float(dist[j] - contact),
                       "tracked_last_10": [int(h[1][j] >= 0) for h in history[w]],
                       "in_view_last_10": [int(h[2][j]) for h in history[w]]}
                kk = match[j]
                if kk >= 0:
                    rec["pos_err"] = float(np.linalg.norm(o["txy"][w][kk] - o["mxy"][w][j]))
                    rec["vel_err"] = float(np.linalg.norm(o["tvel"][w][kk] - o["mvel"][w][j]))
                    rec["speed"] = float(np.linalg.norm(o["mvel"][w][j]))
                acc["collisions"].append(rec)
        if verbose and k % 50 == 0:
            print(f"tick {k}: {running.sum()} running, {time.perf_counter() - start:.0f} s", flush=True)
    acc["never"] += int(np.sum(~np.isnan(episode)))
    outcome = np.asarray(ws.outcome)
    pe, ve = np.asarray(acc["pos_err"]), np.asarray(acc["vel_err"])
    lat = np.asarray(acc["latency"])
    c = acc["causes"]
    res = {
        "seeds": seeds, "drive": drive, "time_limit": time_limit, "tracker": dataclasses.asdict(tcfg),
        "outcomes": outcome.tolist(), "world_ticks": acc["ticks"],
        "in_view": acc["view"], "recall": acc["hit"] / max(acc["view"], 1),
        "detected": acc["detected"] / max(acc["view"], 1),
        **{k: acc[k] / max(acc["view"], 1) for k in ("miss_few_candidates", "miss_crowded", "miss_detected", "miss_other")},
        "pos_err_median": float(np.median(pe)) if len(pe) else None,
        "pos_err_p90": float(np.quantile(pe, 0.9)) if len(pe) else None,
        "vel_err_median": float(np.median(ve)) if len(ve) else None,
        "vel_err_p90": float(np.quantile(ve, 0.9)) if len(ve) else None,
        "false_per_tick": acc["false"] / max(acc["ticks"], 1),
        "false_near_mover_per_tick": acc["false_near"] / max(acc["ticks"], 1),
        "static_candidates_per_tick": acc["static_cand"] / max(acc["ticks"], 1),
        "episodes": acc["episodes"], "never_tracked": acc["never"],
        "latency_median": float(np.median(lat)) if len(lat) else None,
        "latency_p90": float(np.quantile(lat, 0.9)) if len(lat) else None,
        "close": acc["close"], "close_tracked": acc["close_tracked"] / max(acc["close"], 1),
        "mover_returns": int(c.sum()),
        "mover_return_causes": dict(zip(("outside_map", "unobserved", "not_free", "near_occupied", "candidate"),
                                        (c / max(c.sum(), 1)).round(4).tolist())),
        "by_surface_share": {v: {"recall": b["hit"] / max(acc["view"], 1),
                                 "close_tracked": b["close_tracked"] / max(acc["close"], 1),
                                 "false_per_tick": b["false"] / max(acc["ticks"], 1)} for v, b in by_share.items()},
        "collisions": acc["collisions"],
        "wall_s": time.perf_counter() - start,
    }
    return res


def _parse_set(items):
    kw = {}
    for item in items:
        key, value = item.split("=", 1)
        kw[key] = ast.literal_eval(value)
    return kw


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--time", type=float, default=20.0, help="time limit (s)")
    p.add_argument("--drive", choices=("tracker", "oracle"), default="tracker")
    p.add_argument("--seed0", type=int, default=protocol.KIND_SEED["dynamic"])
    p.add_argument("--near", type=float, default=3.0)
    p.add_argument("--close", type=float, default=0.5)
    p.add_argument("--min-returns", type=int, default=5)
    p.add_argument("--set", nargs="*", default=[], help="TrackerConfig overrides, field=value")
    p.add_argument("--surface-shares", type=float, nargs="*", default=[],
                   help="also score these max_surface_share values (run with max_surface_share=1)")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    tcfg = tracker.TrackerConfig(**_parse_set(a.set))
    res = run(a.worlds, a.time, a.drive, tcfg, a.seed0, a.near, a.close, a.min_returns,
              surface_shares=tuple(a.surface_shares))
    for key, value in res.items():
        if key != "tracker":
            print(f"{key}: {value}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
