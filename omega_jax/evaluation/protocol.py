"""The closed-loop evaluation protocols: OMEGA and its baselines on the same seeded layouts of each world kind.

``default`` is a small run (2 layouts of the ``static`` and ``dynamic`` kinds, OMEGA and AGR-Planner without
perception; the 360-degree LiDAR and the simulator's mover states, labelled "oracle movers"); ``paper`` is the
paper's 200 trials (100 static + 100 dynamic, fixed seeds) with only what the robot senses
(:func:`protocol_defaults`: the forward camera with noise, tracked movers, the reference latencies) and the four
methods of its ablation: OMEGA (OccMamba + AGR-Planner), AGR-Planner without perception, the ESDF planner with
OccMamba and without; and the oracle bounds (AGR-Planner + oracle completion: the true scene in the network's
grid, fused by the same rule; + oracle map: the true scene in the whole local map), labelled as such. :func:`run` writes (``ProtocolConfig.out``) results.md / .csv / .json, trials.json, trajectories.npz,
the PNG figures and, with ``videos``, GIF videos of chosen trials. Planning time is the planner's own latency,
measured after the rollouts by separate timed calls on the recorded planning problems, batched as in the loop;
when both planners ran, AGR-Planner and the ESDF planner are also timed paired, one call each on the same
problems recorded from every method's runs (:func:`paired_planning_time`). ``rollout.py`` is its command line.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Literal

import jax
import numpy as np

from omega_jax.evaluation import paired, report, video
from omega_jax.loop import closed_loop, perception, replan, state
from omega_jax.loop.config import ORACLE_COMPLETIONS, ROBOT_SENSES, LatencyConfig, LoopConfig
from omega_jax.planning.config_paths import changed_values, config_value, load_tuned, read_tuned, save_tuned
from omega_jax.planning.planner import PlannerConfig
from omega_jax.planning.problem_sets import Problems, save_problems
from omega_jax.runtime import compile_cache, machine, parallel
from omega_jax.sim import simulator, worlds
from omega_jax.ssc import registry

__all__ = ["METHODS", "PROTOCOLS", "KIND_SEED", "LATENCY_MODELS", "REFERENCE_FPS", "REFERENCE_PLANNER_S",
           "ProtocolConfig", "protocol_defaults", "parse_args", "check_args", "ORACLE_MOVER_SUFFIX", "method_label", "oracle_movers", "method_latency", "latency_description", "planner_config",
           "planner_params_meta", "loop_config", "recorded_problems", "write_problems",
           "paired_planning_time", "run_kind", "write_figures", "write_videos", "save_traces", "run"]

# name -> (planner, completion: "network", "oracle" (the true scene in the network's grid), "oracle_map" (the true
# scene in the whole local map) or None)
METHODS = {
    "omega": ("agr", "network"),
    "agr": ("agr", None),
    "esdf_occmamba": ("esdf", "network"),
    "esdf": ("esdf", None),
    "agr_oracle": ("agr", "oracle"),
    "agr_oracle_map": ("agr", "oracle_map"),
}
PROTOCOLS = {  # name -> (worlds per kind, methods)
    "default": (2, ("omega", "agr")),
    "paper": (100, tuple(METHODS)),
}
KIND_SEED = {"static": 0, "dynamic": 100_000, "toy": 200_000}
# Latency models (``ProtocolConfig.latency_model``): "none", the world waits for every computation; "reference",
# each completion network takes its published frame time (the OMEGA paper's FPS table; the oracle completion
# OccMamba's) and each planner its median single-call time measured here on recorded problems
# (results/planning_time: one core of a 2-core AMD EPYC, jax 0.11.2).
LATENCY_MODELS = ("none", "reference")
REFERENCE_FPS = {"occmamba": 22.1, "sconet": 20.0, "lmscnet": 21.3}
REFERENCE_PLANNER_S = {"agr": 0.0120, "esdf": 0.1715}  # results/planning_time, medians over both world kinds


@dataclasses.dataclass(frozen=True)
class ProtocolConfig:
    """Closed-loop rollouts of OMEGA and baselines. ``loop`` is the closed loop's whole configuration (on the
    command line ``--loop.FIELD`` and ``--loop.PART.FIELD``); its world (``loop.sim.world``) and planner kind are
    set by ``worlds`` and ``methods``."""

    protocol: Literal["default", "paper"] = "default"
    methods: tuple[str, ...] | None = None  # default: the protocol's (omega agr esdf_occmamba esdf)
    perception: str = "occmamba"  # occmamba, none or any registry.MODELS name
    checkpoint: Path | None = None  # a train.py checkpoint (default: the shipped tiny OccMamba, if present)
    worlds: tuple[str, ...] = ("static", "dynamic")
    trials: int | None = None  # per world kind (default: the protocol's)
    seed: int = 0
    loop: LoopConfig = LoopConfig()
    latency_problems: int = 8  # recorded planning problems timed per method (0: skip the timing)
    # problems recorded from every method's runs on which AGR-Planner and the ESDF planner are both timed, one call
    # each, when both planners are among the methods (0: skip)
    paired_problems: int = 32
    # "none": perception and planning take no simulated time; "reference": each method's latency from
    # REFERENCE_FPS and REFERENCE_PLANNER_S (set --loop.latency.* yourself only with "none")
    latency_model: Literal["none", "reference"] = "none"
    devices: int | None = None  # split the worlds over this many devices (default: all visible)
    world_slots: int = 0
    """> 0: each method's trials go through a batch of this many worlds, a finished trial's slot taken by the next
    (ClosedLoop.run_queue: per trial as in all-at-once batches of that many worlds, so against one batch of all
    trials the same up to XLA's rounding, which differs between batch sizes); 0: all trials in one batch"""
    planner_params: str = ""
    """a tuned-parameters file (``python -m omega_jax.experiments tune``'s tuned.json, ``planning.save_tuned``) set
    on ``loop.planner``, the planner config of every method's loop (both planner kinds), before anything runs; "":
    none"""
    save_problems: str = ""
    """a ``.npz`` file (``planning.save_problems``; the experiments' ``recorded`` family) for the planning problems
    recorded from every run (the last planner call of each world in each chunk), labelled "method|world kind"; "":
    none"""
    out: Path = Path("runs/rollout")
    plots: bool = True
    videos: tuple[int, ...] = ()  # trial indices (per method and world kind) to render as GIF videos
    video_size: tuple[int, int] = (320, 240)  # pixels (width, height)
    progress: bool = True


def protocol_defaults(name: str) -> ProtocolConfig:
    """The options a protocol starts from. ``paper``: only what the robot senses (``loop.config.ROBOT_SENSES``: the
    forward camera with the D435i's noise, movers from the tracker, no blind reversing) and the ``reference``
    latency model; ``default``: :class:`ProtocolConfig`'s (the 360-degree LiDAR, the simulator's mover states, no
    latency), a quick look at the loop."""
    if name == "paper":
        return ProtocolConfig(protocol="paper", loop=ROBOT_SENSES, latency_model="reference")
    if name == "default":
        return ProtocolConfig()
    raise SystemExit(f"--protocol {name!r}: choose from {sorted(PROTOCOLS)}")


def parse_args(argv: list[str]) -> ProtocolConfig:
    """``rollout.py``'s command line: tyro over :class:`ProtocolConfig` starting from :func:`protocol_defaults` of
    the ``--protocol`` given (so ``--help`` with it shows that protocol's defaults, and every flag overrides)."""
    import tyro

    name = "default"
    for i, arg in enumerate(argv):
        if arg == "--protocol" and i + 1 < len(argv):
            name = argv[i + 1]
        elif arg.startswith("--protocol="):
            name = arg.split("=", 1)[1]
    # Options may follow the sensor's subcommand (loop.sensing.sensor:camera).
    return tyro.cli(ProtocolConfig, args=argv, default=protocol_defaults(name),
                    config=(tyro.conf.CascadeSubcommandArgs,))


def check_args(args: ProtocolConfig) -> tuple[tuple[str, ...], str | None]:
    """The methods to run and the network name (None: no perception); a clear SystemExit for bad options."""
    names = args.methods or PROTOCOLS[args.protocol][1]
    unknown = [m for m in names if m not in METHODS]
    if unknown:
        raise SystemExit(f"--methods: unknown {unknown}; choose from {sorted(METHODS)}")
    bad_worlds = [w for w in args.worlds if w not in KIND_SEED]
    if bad_worlds:
        raise SystemExit(f"--worlds: unknown {bad_worlds}; choose from {sorted(KIND_SEED)}")
    # A repeat would run the same seeds twice and pool them into one row with intervals too narrow.
    for flag, given in (("--methods", names), ("--worlds", args.worlds)):
        repeated = sorted({v for v in given if given.count(v) > 1})
        if repeated:
            raise SystemExit(f"{flag}: {repeated} given more than once")
    if args.perception != "none" and args.perception not in registry.MODELS:
        raise SystemExit(f"--perception {args.perception!r}: choose none or one of {sorted(registry.MODELS)}")
    if args.checkpoint is not None and not args.checkpoint.exists():
        raise SystemExit(f"--checkpoint {args.checkpoint}: no such file or folder")
    if args.checkpoint is not None and args.perception == "none":
        raise SystemExit(f"--checkpoint {args.checkpoint} with --perception none: drop one of them")
    if args.perception == "none":
        needing = [m for m in names if METHODS[m][1] == "network"]
        if args.methods and needing:
            raise SystemExit(f"--perception none: methods {needing} need a network")
        names = tuple(m for m in names if METHODS[m][1] != "network")
    uses_net = any(METHODS[m][1] == "network" for m in names)
    for flag, value in (("--latency-problems", args.latency_problems), ("--paired-problems", args.paired_problems)):
        if value < 0:
            raise SystemExit(f"{flag} must be >= 0, got {value}")
    if args.world_slots < 0:
        raise SystemExit(f"--world-slots must be >= 0, got {args.world_slots}")
    if args.trials is not None and args.trials < 1:
        raise SystemExit(f"--trials must be >= 1, got {args.trials}")
    default = LoopConfig()
    if args.latency_model != "none" and args.loop.latency != default.latency:
        raise SystemExit(f"--loop.latency.*: --latency-model {args.latency_model} sets each method's latencies; "
                         "use --latency-model none to set them yourself")
    if args.latency_model == "reference" and uses_net and args.perception not in REFERENCE_FPS:
        raise SystemExit(f"--latency-model reference: no published frame rate for {args.perception!r} "
                         f"(known: {sorted(REFERENCE_FPS)})")
    if args.loop.sim.world != default.sim.world:
        raise SystemExit("--loop.sim.world.*: the protocol sets each world kind's config; choose kinds with --worlds")
    if args.loop.planner_kind != default.planner_kind:
        raise SystemExit("--loop.planner-kind: the protocol sets the planner by method; choose them with --methods")
    if args.loop.fusion.completion != default.fusion.completion:
        raise SystemExit("--loop.fusion.completion: the protocol sets it by method (agr_oracle); use --methods")
    try:
        dataclasses.replace(args.loop, planner=planner_config(args))  # the loop's own checks of the planner
    except ValueError as err:
        raise SystemExit(f"--planner-params {err}") from err
    if args.save_problems and not args.save_problems.endswith(".npz"):
        raise SystemExit(f"--save-problems {args.save_problems}: name a .npz file")
    try:
        parallel.make_mesh(args.devices)
    except ValueError as err:
        raise SystemExit(str(err)) from err
    if args.videos:
        trials = args.trials or PROTOCOLS[args.protocol][0]
        outside = [i for i in args.videos if not 0 <= i < trials]
        if outside:
            raise SystemExit(f"--videos: trial indices {outside} outside 0..{trials - 1}")
        try:  # before the rollouts, so that a machine that cannot render loses no results
            video.VideoConfig(*args.video_size)
            video.check_renderer()
        except (ValueError, RuntimeError) as err:
            raise SystemExit(f"--videos: {err}") from err
    return tuple(names), (args.perception if uses_net else None)


ORACLE_MOVER_SUFFIX = {"": "", "oracle": " + oracle movers", "oracle_all": " + all movers (oracle)"}


def method_label(method: str, net: str | None, oracle_movers: str = "") -> str:
    """A method's row label; ``oracle_movers`` (:func:`oracle_movers`): the mover source when the run's movers come
    from the simulator's states (a ground-truth bound), said in the label (``ORACLE_MOVER_SUFFIX``), else ""."""
    suffix = ORACLE_MOVER_SUFFIX[oracle_movers]
    planner_name = {"agr": "AGR-Planner", "esdf": "ESDF"}[METHODS[method][0]]
    if method == "omega":
        return ("OMEGA" if net == "occmamba" else f"OMEGA ({net})") + suffix
    completion = METHODS[method][1]
    if completion == "oracle":
        return f"{planner_name} + oracle completion" + suffix
    if completion == "oracle_map":
        return f"{planner_name} + oracle map" + suffix
    return (f"{planner_name} + {net}" if completion else f"{planner_name} (no perception)") + suffix


def oracle_movers(args: ProtocolConfig) -> str:
    """The mover source a run's labels name ("oracle" or "oracle_all": the simulator's mover states stand in for a
    tracker) when a world kind of the run has movers and they are tracked that way, else "". One label for every
    world kind of a run, so that its rows over all kinds stay one method."""
    movers = any(worlds.world_config(kind).n_movers for kind in args.worlds)
    source = args.loop.movers.source
    return source if movers and args.loop.movers.track and source in ORACLE_MOVER_SUFFIX else ""


def method_latency(args: ProtocolConfig, planner_kind: str, completion: str | None) -> LatencyConfig:
    """The latencies (s) a method runs with under ``args.latency_model``."""
    if args.latency_model == "none":
        return args.loop.latency
    planner_s = REFERENCE_PLANNER_S[planner_kind]
    if planner_s is None:
        raise SystemExit(f"--latency-model reference: no measured latency for planner {planner_kind!r} yet")
    net = "occmamba" if completion in ORACLE_COMPLETIONS else args.perception
    perception_s = 0.0 if completion is None else 1.0 / REFERENCE_FPS[net]
    return LatencyConfig(planner=planner_s, perception=perception_s)


def latency_description(args: ProtocolConfig, methods: tuple[str, ...]) -> str:
    """Which latency model ran, with each method's latencies, for the results' provenance line."""
    if args.latency_model == "none":
        lat = args.loop.latency
        return f"none (perception {lat.perception} s, planner {lat.planner} s for every method)"
    parts = []
    for m in methods:
        lat = method_latency(args, *METHODS[m])
        parts.append(f"{m}: perception {lat.perception * 1e3:.1f} ms, planner {lat.planner * 1e3:.1f} ms")
    return "reference (" + "; ".join(parts) + ")"


def planner_config(args: ProtocolConfig) -> PlannerConfig:
    """``args.loop.planner`` with the parameters of the ``args.planner_params`` file set (none: as it is); a
    ValueError naming the file, and the parameter, when the file or a parameter is bad."""
    return load_tuned(args.planner_params, args.loop.planner) if args.planner_params else args.loop.planner


def planner_params_meta(args: ProtocolConfig) -> dict | None:
    """The results' record of a ``planner_params`` file: {"file", "values": {path: value as set}} (None: none)."""
    if not args.planner_params:
        return None
    planner = planner_config(args)
    return {"file": args.planner_params,
            "values": {path: config_value(planner, path) for path in read_tuned(args.planner_params)}}


def loop_config(args: ProtocolConfig, kind: str, planner_kind: str, completion: str | None = "network") -> LoopConfig:
    """``args.loop`` in world kind ``kind`` with planner ``planner_kind`` (its config :func:`planner_config`),
    completion kind ``completion`` (None: no perception) and the latency model's latencies."""
    sim = dataclasses.replace(args.loop.sim, world=worlds.world_config(kind))
    fusion = dataclasses.replace(args.loop.fusion, completion=completion or "network")
    return dataclasses.replace(args.loop, sim=sim, planner_kind=planner_kind, fusion=fusion,
                               planner=planner_config(args), latency=method_latency(args, planner_kind, completion))


def _layouts(s: simulator.Sim, seeds: list[int]) -> worlds.Layout:
    keys = jax.numpy.stack([jax.random.key(seed) for seed in seeds])
    return jax.vmap(lambda k: worlds.sample_layout(k, s.cfg.world, s.cfg.robot))(keys)


def _progress(args: ProtocolConfig, total: float, label: str):
    """A tqdm bar over simulated seconds (or nothing) and the list collecting (sim s, wall s) per chunk."""
    chunks = []
    bar = None
    if args.progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=label, unit="sim s", leave=False)

    def update(sim_s, wall_s):
        chunks.append((sim_s, wall_s))
        if bar is not None:
            bar.update(sim_s)

    return update, chunks, bar


class _ProblemRecorder:
    """The planning problems of a run's worlds: after each chunk, the last planner call of every world that planned
    in it while running (occupancy bit-packed on the host), each with the recorder's ``label`` at the time (the
    run's "method|world kind"; None: unlabelled)."""

    def __init__(self):
        self.problems: list[dict] = []
        self.label: str | None = None

    def __call__(self, before: state.WorldState, after: state.WorldState) -> None:
        planned = (np.asarray(before.outcome) == state.RUNNING) & (
            np.asarray(after.stats.replans) > np.asarray(before.stats.replans))
        problem = jax.tree.map(np.asarray, after.problem)
        for w in np.flatnonzero(planned):
            one = jax.tree.map(lambda a, w=w: a[w], problem)
            self.problems.append({"occupancy": np.packbits(one.occupancy), "problem": one.replace(occupancy=None),
                                  "label": self.label})

    @staticmethod
    def occupancy(chosen: list[dict], shape: tuple[int, ...]) -> np.ndarray:
        """(W, X, Y, Z) bool: the chosen problems' occupancy unpacked (``shape``: the local map's)."""
        return np.stack([np.unpackbits(c["occupancy"], count=int(np.prod(shape))).reshape(shape).astype(bool)
                         for c in chosen])

    @staticmethod
    def stack(chosen: list[dict], shape: tuple[int, ...]) -> state.PlanProblem:
        """The chosen problems as one PlanProblem (leading axis W) with their occupancy (W, X, Y, Z) unpacked."""
        stacked = jax.tree.map(lambda *xs: np.stack(xs), *(c["problem"] for c in chosen))
        return jax.tree.map(jax.numpy.asarray, stacked.replace(occupancy=_ProblemRecorder.occupancy(chosen, shape)))


# A padded mover row of a recorded problem without movers (or with fewer than others): far away, still and of no
# size, as the loop's unseen tracks (loop.tracking.planner_movers), so no plan comes near it.
_NO_MOVER = np.array([1e4, 1e4, 0.0, 0.0, 0.0], np.float32)


def recorded_problems(recorded: list[dict], shape: tuple[int, ...], resolution: float) -> Problems:
    """The problems a :class:`_ProblemRecorder` recorded as ``planning.Problems`` (B = len(recorded)), field for
    field of ``loop.state.PlanProblem`` (start = start_pos) with ``resolution`` (m, the local map's) per problem and
    occupancy (B, X, Y, Z) of the local map's ``shape``, its origin the map's world-frame corner. Movers (B, K, 5)
    when any problem has some, K the most any has, the others padded with far-away rows of radius 0 (``_NO_MOVER``;
    None when none has movers); labels (B,) when every problem has one."""
    ps = [c["problem"] for c in recorded]
    field = lambda name: np.stack([np.asarray(getattr(p, name), np.float32) for p in ps])
    k = max((len(p.movers) for p in ps if p.movers is not None), default=None)
    movers = None
    if k is not None:
        pad = lambda m: np.concatenate([np.asarray(m, np.float32), np.tile(_NO_MOVER, (k - len(m), 1))])
        movers = np.stack([pad(np.zeros((0, 5), np.float32) if p.movers is None else p.movers) for p in ps])
    labels = [c.get("label") for c in recorded]
    return Problems(occupancy=_ProblemRecorder.occupancy(recorded, shape), origin=field("origin"),
                    resolution=np.full(len(ps), resolution, np.float32), start=field("start_pos"), goal=field("goal"),
                    start_vel=field("start_vel"), start_acc=field("start_acc"), goal_vel=field("goal_vel"),
                    movers=movers, labels=None if None in labels else np.array(labels))


def paired_planning_time(args: ProtocolConfig, kind: str, recorded: list[dict]) -> dict | None:
    """AGR-Planner and the ESDF planner timed on the same ``args.paired_problems`` problems, drawn (seeded by
    ``args.seed``) from those recorded in one world kind's runs: per-problem times (``replan.planning_times``, one
    call each, as one robot plans) and :func:`omega_jax.evaluation.paired.paired_speedup` of AGR over ESDF."""
    if not recorded or not args.paired_problems:
        return None
    rng = np.random.default_rng(args.seed)
    pick = sorted(rng.choice(len(recorded), min(args.paired_problems, len(recorded)), replace=False))
    problems = _ProblemRecorder.stack([recorded[i] for i in pick], args.loop.map.shape)
    times = {p: replan.planning_times(loop_config(args, kind, p, None), problems) for p in ("agr", "esdf")}
    row = paired.paired_speedup(times["agr"], times["esdf"])
    return {"world": kind, **row, "times_ms": {p: t.tolist() for p, t in times.items()}}


def run_kind(args: ProtocolConfig, kind: str, methods: tuple[str, ...], net, mesh,
             recorded: list[dict] | None = None) -> tuple[list[dict], dict, dict]:
    """Every method on the same layouts of one world kind (split over ``mesh``): trial records, traces and timing
    (with ``planning_paired``: :func:`paired_planning_time` when both planners ran); ``recorded``: a list the
    planning problems of every run are appended to (:class:`_ProblemRecorder`'s, labelled "method|kind")."""
    trials = args.trials or PROTOCOLS[args.protocol][0]
    seeds = [args.seed * 1_000_000 + KIND_SEED[kind] + i for i in range(trials)]
    records, traces, timing = [], {}, {"wall_s": 0.0, "world_sim_s": 0.0, "steady_wall_s": 0.0, "steady_world_sim_s": 0.0}
    both_planners = {METHODS[m][0] for m in methods} == {"agr", "esdf"}
    paired = both_planners and args.paired_problems
    recorder = _ProblemRecorder() if paired or recorded is not None else None
    # Methods that share a planner and a completion kind share one compiled loop.
    def group(m):  # network and no perception share a program (use_perception tells them apart); oracles do not
        planner_kind, completion = METHODS[m]
        return planner_kind, completion if completion in ORACLE_COMPLETIONS else None

    for planner_kind, oracle in dict.fromkeys(map(group, methods)):
        mine = [m for m in methods if group(m) == (planner_kind, oracle)]
        with_net = any(METHODS[m][1] == "network" for m in mine)
        cfg = loop_config(args, kind, planner_kind, oracle or ("network" if with_net else None))
        loop = closed_loop.ClosedLoop(cfg, net if with_net else None, mesh if mesh.size > 1 else None)
        layouts = _layouts(loop.sim, seeds)
        for method in mine:
            label = method_label(method, net.name if net else None, oracle_movers(args))
            update, chunks, bar = _progress(args, cfg.num_ticks * cfg.tick_dt, f"{label} / {kind}")
            use = METHODS[method][1] is not None
            if recorder is not None:
                recorder.label = f"{method}|{kind}"
            if args.world_slots:
                ws, trace = loop.run_queue(layouts, args.world_slots, use_perception=use, progress=update,
                                           on_chunk=recorder)
            else:
                ws, trace = loop.run(layouts, use_perception=use, progress=update, on_chunk=recorder)
            if bar is not None:
                bar.close()
            latency = float("nan")
            if args.latency_problems:
                one_by_one = cfg.batching.plan_batch and not cfg.batching.plan_pool
                n = min(args.latency_problems, trials) if one_by_one else trials
                latency = replan.planning_latency(cfg, jax.tree.map(lambda a: a[:n], ws.problem))
            records += report.trial_records(label, kind, seeds, closed_loop.trial_metrics(ws), latency)
            traces[(label, kind)] = (trace, ws, layouts, loop)
            timing["wall_s"] += sum(w for _, w in chunks)
            batch = min(args.world_slots, trials) if args.world_slots else trials  # worlds each chunk advanced
            timing["world_sim_s"] += batch * sum(s for s, _ in chunks)
            timing["steady_wall_s"] += sum(w for _, w in chunks[1:])
            timing["steady_world_sim_s"] += batch * sum(s for s, _ in chunks[1:])
    timing["planning_paired"] = paired_planning_time(args, kind, recorder.problems) if paired else None
    if recorded is not None:
        recorded += recorder.problems
    return records, traces, timing


def write_problems(args: ProtocolConfig, recorded: list[dict]) -> dict[str, Path]:
    """The recorded planning problems to ``args.save_problems`` (:func:`recorded_problems`, ``planning.save_problems``)
    and beside it, as ``NAME.planner.json``, the loop's planner config (:func:`planner_config`) as the paths where
    it differs from ``PlannerConfig()`` (``planning.save_tuned``: a sweep's ``--planner-params`` plans them as the loop
    did); {file name: path}, empty (and a line printed) when no problem was recorded."""
    if not recorded:
        print(f"--save-problems: no planning problems recorded, {args.save_problems} not written")
        return {}
    problems = recorded_problems(recorded, args.loop.map.shape, args.loop.map.resolution)
    path = save_problems(args.save_problems, problems)
    config = Path(args.save_problems).with_suffix(".planner.json")
    meta = {"problems": str(path), "planner_params_file": args.planner_params or None}
    save_tuned(config, changed_values(planner_config(args)), meta)
    print(f"--save-problems: {len(problems)} planning problems ({problems.occupancy.shape[1:]} voxels of "
          f"{args.loop.map.resolution} m) written to {path}, the loop's planner config to {config}")
    return {path.name: path, config.name: config}


def _ticks_run(trace: state.Trace, w: int) -> int:
    """Ticks of world w up to and including the one its trial ended in."""
    running = trace.outcome[:, w] == state.RUNNING
    return len(running) if running.all() else int(np.argmin(running)) + 1


def _file_name(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text).strip("_")


def write_figures(out: Path, rows, records, traces) -> list[Path]:
    """The PNG figures: summary, moving time, trajectories (first two trials per method and kind), local maps."""
    paths = [report.plot_summary(rows, out / "summary.png"),
             report.plot_moving_time(records, out / "moving_time.png")]
    panels = []
    for (label, kind), (trace, ws, layouts, _) in traces.items():
        world = worlds.world_config(kind)
        for w in range(min(2, trace.pos.shape[1])):
            layout = {k: np.asarray(v[w]) for k, v in vars(layouts).items()}
            last = _ticks_run(trace, w)
            outcome = state.OUTCOMES[int(np.asarray(ws.outcome)[w])]
            panels.append({"title": f"{label} / {kind} #{w}: {outcome}", "world": world, "layout": layout,
                           "pos": np.concatenate([layout["start"][None], trace.pos[:last, w]]),
                           "airborne": np.concatenate([[False], trace.airborne[:last, w]]),
                           "start": layout["start"], "goal": layout["goal"]})
    paths.append(report.plot_trajectories(panels, out / "trajectories.png"))
    for (label, kind), (trace, ws, _, loop) in traces.items():
        m = jax.tree.map(lambda a: np.asarray(a[0]), ws.map)
        paths.append(report.plot_local_map(m.logodds, m.observed, m.origin, loop.config.map.resolution,
                                           out / f"local_map_{_file_name(f'{label}_{kind}')}.png",
                                           np.asarray(ws.sim.data.qpos[0, :3]), f"{label} / {kind} #0 at the end"))
    return paths


def write_videos(out: Path, traces, trials: tuple[int, ...], cfg: video.VideoConfig) -> list[Path]:
    """A GIF per chosen trial, method and world kind, in real time (one frame per sensor tick)."""
    paths = []
    for (label, kind), (trace, ws, layouts, loop) in traces.items():
        tick_dt = loop.config.tick_dt
        for w in trials:
            n = _ticks_run(trace, w)
            times = tick_dt * np.arange(1, n + 1)
            outcome = state.OUTCOMES[int(np.asarray(ws.outcome)[w])]
            captions = [f"{label} / {kind} #{w}  {t:4.1f} s  {'air' if air else 'ground'}"
                        for t, air in zip(times, trace.airborne[:n, w])]
            captions[-1] += f"  {outcome}"
            frames = video.trial_frames(loop.sim, jax.tree.map(lambda a: a[w], layouts), trace.pos[:n, w],
                                        trace.quat[:n, w], trace.airborne[:n, w], times, cfg, captions)
            paths.append(video.write_gif(frames, out / f"video_{_file_name(f'{label}_{kind}')}_{w}.gif", 1 / tick_dt))
    return paths


def save_traces(path: Path, traces) -> Path:
    arrays = {}
    for (label, kind), (trace, _, _, _) in traces.items():
        arrays[f"{label}|{kind}|pos"] = trace.pos
        arrays[f"{label}|{kind}|quat"] = trace.quat
        arrays[f"{label}|{kind}|airborne"] = trace.airborne
    np.savez_compressed(path, **arrays)
    return path


def run(args: ProtocolConfig) -> dict:
    """Every method of ``args`` on every world kind: prints the table, writes the results and figures, returns
    {"rows", "trials", "meta", "paths"}; a clear SystemExit for bad options (before anything runs)."""
    methods, net_name = check_args(args)
    compile_cache.enable()
    net = None
    if net_name is not None:
        try:
            net = perception.load_perception(net_name, args.checkpoint, seed=args.seed)
        except (FileNotFoundError, RuntimeError, ValueError) as err:
            raise SystemExit(f"perception: {err}") from err
        print(f"perception: {net.name} on a {net.config.grid_shape} grid of {net.config.voxel_size} m from "
              f"{net.config.origin} (LiDAR frame), weights: {net.source}")
    mesh = parallel.make_mesh(args.devices)
    start = time.perf_counter()
    records, traces = [], {}
    timing = {"wall_s": 0.0, "world_sim_s": 0.0, "steady_wall_s": 0.0, "steady_world_sim_s": 0.0}
    planning_paired = []
    recorded = [] if args.save_problems else None
    for kind in args.worlds:
        recs, trs, tim = run_kind(args, kind, methods, net, mesh, recorded)
        records += recs
        traces.update(trs)
        if tim["planning_paired"] is not None:
            planning_paired.append(tim["planning_paired"])
        timing = {k: timing[k] + tim[k] for k in timing}
    total = time.perf_counter() - start
    rows = report.summarize(records)
    meta = {"command": " ".join(sys.argv), "args": {k: str(v) for k, v in vars(args).items()},
            "latency_model": latency_description(args, methods), "planner_params": planner_params_meta(args),
            **machine.machine_info(), "devices": mesh.size, "perception_weights": net.source if net else None,
            "total_wall_s": total, **timing,
            "world_sim_s_per_wall_s": timing["world_sim_s"] / max(timing["wall_s"], 1e-9),
            "steady_world_sim_s_per_wall_s": timing["steady_world_sim_s"] / max(timing["steady_wall_s"], 1e-9)}
    saved = write_problems(args, recorded) if recorded is not None else {}
    meta["saved_problems"] = {"file": args.save_problems, "problems": len(recorded)} if recorded is not None else None
    paths = report.write_results(rows, records, args.out, meta, planning_paired) | saved
    paths["trajectories.npz"] = save_traces(args.out / "trajectories.npz", traces)
    # The table first: a plot or a render that fails afterwards leaves it printed and its files written.
    print(report.markdown_table(rows))
    print(report.provenance_line(meta))
    print(f"\n{len(records)} trials in {total:.0f} s wall ({timing['wall_s']:.0f} s in rollouts, compilation included); "
          f"{meta['world_sim_s_per_wall_s']:.2f} simulated world-seconds per wall second "
          f"({meta['steady_world_sim_s_per_wall_s']:.2f} after compilation) on {meta['device']}; "
          f"results in {args.out}")
    if args.plots:
        paths.update({p.name: p for p in write_figures(args.out, rows, records, traces)})
    if args.videos:
        cfg = video.VideoConfig(*args.video_size)
        paths.update({p.name: p for p in write_videos(args.out, traces, args.videos, cfg)})
    return {"rows": rows, "trials": records, "meta": meta, "paths": paths}
