"""Mover tracker from sensor returns: Kalman equations, clustering, centroid bias, tracking simulated cylinders
scanned by the LiDAR and the depth camera (robot at rest and moving), static clutter, leaving and re-entering the
view, vmap over worlds, config validation.

Every scenario runs the whole pipeline of :func:`tracker.track_scan` with the local map built from the same scans
(``integrate_cloud`` with the tracker's ``mark``), starting from an empty map, at 10 Hz.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.geometry import primitives, raycast
from omega_jax.mapping import local_map as lm
from omega_jax.mapping import tracker as tr

MAP = lm.MapConfig(shape=(64, 64, 32), resolution=0.1, z_min=0.0, max_range=5.0)
CFG = tr.TrackerConfig(max_tracks=8, max_detections=8)
LIDAR = raycast.Lidar()
CAMERA = raycast.DepthCamera()
MOVER = 4
N_BOX, N_CAPSULE, N_MOVER = 4, 16, 3
DT = 0.1
ROBOT_Z = 0.1  # the robot's base on its wheels


def _f(a):
    return jnp.asarray(a, jnp.float32)


def _prims(pos, size, cls, rot=None, valid=None):
    pos = np.asarray(pos, float).reshape(-1, 3)
    n = len(pos)
    rot = np.tile(np.eye(3), (n, 1, 1)) if rot is None else np.asarray(rot)
    valid = np.ones(n, bool) if valid is None else np.asarray(valid)
    return primitives.Prims(_f(pos), _f(rot), _f(np.asarray(size, float).reshape(-1, 3)), jnp.full(n, cls, jnp.int32),
                            jnp.asarray(valid))


def _yaw(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _statics(walls=(), rings=()):
    """Fixed-count static obstacles: walls (x, y, yaw) as 2 x 0.2 x 1.5 m boxes, rings (x, y, z, yaw) of radius
    0.6 m built of 8 capsule chords each (as the worlds' rings); unused slots invalid."""
    box_pos, box_rot, box_valid = np.zeros((N_BOX, 3)), np.tile(np.eye(3), (N_BOX, 1, 1)), np.zeros(N_BOX, bool)
    for i, (x, y, a) in enumerate(walls):
        box_pos[i], box_rot[i], box_valid[i] = (x, y, 0.75), _yaw(a), True
    cap_pos, cap_rot = np.zeros((N_CAPSULE, 3)), np.tile(np.eye(3), (N_CAPSULE, 1, 1))
    cap_size, cap_valid = np.tile([0.05, 0.2, 0.0], (N_CAPSULE, 1)), np.zeros(N_CAPSULE, bool)
    ang = np.linspace(0, 2 * np.pi, 9)
    for i, (x, y, z, a) in enumerate(rings):
        pts = 0.6 * np.stack([np.zeros(9), np.cos(ang), np.sin(ang)], -1) @ _yaw(a).T + [x, y, z]
        for j in range(8):
            k = 8 * i + j
            a_, b_ = pts[j], pts[j + 1]
            axis = (b_ - a_) / np.linalg.norm(b_ - a_)
            # Rotation whose local z is the chord's axis.
            other = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
            ex = np.cross(other, axis)
            ex /= np.linalg.norm(ex)
            cap_pos[k], cap_rot[k] = (a_ + b_) / 2, np.stack([ex, np.cross(axis, ex), axis], -1)
            cap_size[k], cap_valid[k] = (0.05, np.linalg.norm(b_ - a_) / 2, 0.0), True
    return (_prims(box_pos, np.tile([1.0, 0.1, 0.75], (N_BOX, 1)), 2, box_rot, box_valid),
            _prims(cap_pos, cap_size, 3, cap_rot, cap_valid))


def _scene(statics, movers_xy, movers_valid):
    box, capsule = statics
    n = movers_xy.shape[0]
    cyl = primitives.Prims(jnp.concatenate([movers_xy, jnp.full((n, 1), 1.5)], -1),
                           jnp.broadcast_to(jnp.eye(3), (n, 3, 3)), jnp.tile(_f([0.3, 1.5, 0.0]), (n, 1)),
                           jnp.full(n, MOVER, jnp.int32), movers_valid)
    plane = _prims([[0, 0, 0]], [[0, 0, 0.1]], 1)
    return primitives.Scene(plane=plane, box=box, capsule=capsule, cylinder=cyl)


def _step_fn(sensor, cfg=CFG):
    """One 10 Hz tick: scan, track, integrate the map (re-centred on the robot). Not jitted."""

    def step(state, m, t, pos, yaw, statics, movers_xy, movers_valid):
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        rot = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        pc = raycast.scan(sensor, _scene(statics, movers_xy, movers_valid), pos, rot)
        pts = pos + pc.points @ rot.T
        m = lm.recenter(MAP, m, pos.at[2].set(0.0))
        state, det, mark = tr.track_scan(cfg, MAP, state, m, pts, pc.hit, pos + rot @ _f(sensor.offset), t)
        m = lm.integrate_cloud(MAP, m, pos, rot, sensor.offset, sensor.directions(), pc.dist, mark)
        on_mover = pc.hit & (pc.cls == MOVER)
        # Returns on each mover (for visibility in the checks).
        near = jnp.linalg.norm(pts[None, :, :2] - movers_xy[:, None], axis=-1) < 0.35
        seen = jnp.sum(near & on_mover[None], axis=1)
        return state, m, det, seen

    return step


STEPS = {}


def _jit_step(sensor, cfg=CFG):
    if (sensor, cfg) not in STEPS:
        STEPS[sensor, cfg] = jax.jit(_step_fn(sensor, cfg))
    return STEPS[sensor, cfg]


def _run(sensor, movers, robot, duration, statics=None, cfg=CFG):
    """Run a scenario. movers(t) -> (xy (3, 2), vel (3, 2), valid (3,)); robot(t) -> (pos (3,), yaw). Returns a
    dict of per-tick numpy histories."""
    step = _jit_step(sensor, cfg)
    statics = _statics() if statics is None else statics
    state = tr.init_tracks(cfg)
    pos0, _ = robot(0.0)
    m = lm.empty_map(MAP, jnp.asarray([pos0[0], pos0[1], 0.0]))
    hist = {k: [] for k in ("t", "x", "confirmed", "alive", "ids", "true_xy", "true_vel", "valid", "seen", "ndet",
                            "pos", "yaw", "t_update", "reported")}
    for i in range(round(duration / DT) + 1):
        t = i * DT
        xy, vel, valid = movers(t)
        pos, yaw = robot(t)
        state, m, det, seen = step(state, m, _f(t), _f(pos), _f(yaw), statics, _f(xy), jnp.asarray(valid))
        for k, v in (("t", t), ("x", state.x), ("confirmed", state.confirmed), ("alive", state.alive),
                     ("ids", state.ids), ("true_xy", xy), ("true_vel", vel), ("valid", valid), ("seen", seen),
                     ("ndet", det.valid.sum()), ("pos", pos), ("yaw", yaw),
                     ("t_update", state.t_update), ("reported", tr.predicted(cfg, state, _f(t))[2])):
            hist[k].append(np.asarray(v))
    return {k: np.stack(v) for k, v in hist.items()}


def _errors(h, settle=1.0):
    """Per tick and true mover: the position / velocity error (m, m/s) of the nearest reported track (confirmed
    and moving, :func:`tracker.predicted`; nan: none within 1 m), the age (s) of that track since its birth, and
    per tick the number of reported tracks farther than 1 m from every true mover (false tracks)."""
    birth = {}
    n_t, n_m = h["valid"].shape
    pos_err, vel_err, age = (np.full((n_t, n_m), np.nan) for _ in range(3))
    false = np.zeros(n_t, int)
    for i in range(n_t):
        for k in np.flatnonzero(h["alive"][i]):
            birth.setdefault(int(h["ids"][i, k]), h["t"][i])
        conf = np.flatnonzero(h["reported"][i])
        tracks = h["x"][i, conf]
        truth = np.where(h["valid"][i][:, None], h["true_xy"][i], 1e6)
        if len(conf):
            d = np.linalg.norm(tracks[:, None, :2] - truth[None], axis=-1)  # (tracks, movers)
            false[i] = int(np.sum(d.min(1) > 1.0))
            owner = np.argmin(d, axis=1)  # each track belongs to its nearest mover
            for j in range(n_m):
                mine = np.flatnonzero((owner == j) & (d[:, j] <= 1.0))
                if h["valid"][i, j] and len(mine):
                    k = mine[np.argmin(d[mine, j])]
                    pos_err[i, j] = d[k, j]
                    vel_err[i, j] = np.linalg.norm(tracks[k, 2:] - h["true_vel"][i, j])
                    age[i, j] = h["t"][i] - birth[int(h["ids"][i, conf[k]])]
    return pos_err, vel_err, age, false


def _in_view(h, sensor):
    """(ticks, movers) bool: movers wholly inside the sensor's horizontal field of view, at least 1 m away and
    seen by at least 10 returns (the LiDAR sees all around; the camera's view is +-hfov/2 about the robot's yaw)."""
    rel = h["true_xy"] - h["pos"][:, None, :2]
    d = np.linalg.norm(rel, axis=-1)
    ok = h["valid"] & (d >= 1.0) & (h["seen"] >= 10)
    if isinstance(sensor, raycast.DepthCamera):
        bearing = np.abs(np.angle(np.exp(1j * (np.arctan2(rel[..., 1], rel[..., 0]) - h["yaw"][:, None]))))
        ok &= bearing + np.arcsin(np.clip(0.3 / d, 0, 1)) < np.radians(sensor.hfov_deg) / 2
    return ok


def _straight(xy0, vel):
    xy0, vel = np.asarray(xy0, float), np.asarray(vel, float)
    return lambda t: (xy0 + vel * t, vel)


def _turning(centre, radius, speed, phase):
    w = speed / radius

    def f(t):
        a = phase + w * t
        return (np.asarray(centre) + radius * np.array([np.cos(a), np.sin(a)]),
                speed * np.array([-np.sin(a), np.cos(a)]))

    return f


def _movers(*paths):
    def f(t):
        xy, vel, valid = np.zeros((N_MOVER, 2)), np.zeros((N_MOVER, 2)), np.zeros(N_MOVER, bool)
        for j, p in enumerate(paths):
            if p is not None:
                xy[j], vel[j] = p(t)
                valid[j] = True
        xy[~valid] = 50.0 + 5 * np.flatnonzero(~valid)[:, None]  # far away and invalid
        return xy, vel, valid

    return f


def _at_rest(x=0.0, y=0.0, yaw=0.0):
    return lambda t: (np.array([x, y, ROBOT_Z]), yaw)


def _driving(v=(0.4, 0.1), yaw0=0.0, yaw_rate=0.15):
    return lambda t: (np.array([v[0] * t, v[1] * t, ROBOT_Z]), yaw0 + yaw_rate * t)


# Scenarios: movers that stay apart (at least 0.7 m between surfaces), inside the local map (within 3.2 m of the
# robot) and clear of the robot (at least 1 m between centres).
LIDAR_MOVERS = _movers(_straight([2.5, -1.5], [0.0, 0.5]), _straight([-1.5, -1.0], [0.0, 0.5]),
                       _turning([0.0, -2.0], 1.0, 0.6, np.pi))
CAMERA_MOVERS = _movers(_straight([2.8, -1.8], [0.0, 0.4]), None, _turning([1.5, 1.0], 0.6, 0.5, 0.0))
LIDAR_ROBOTS = {"rest": _at_rest(), "driving": _driving(v=(0.2, 0.0), yaw_rate=0.15)}
CAMERA_ROBOTS = {"rest": _at_rest(), "driving": lambda t: (np.array([-0.5 + 0.2 * t, 0.0, ROBOT_Z]), 0.15 * np.sin(t))}
CLUTTER = _statics(walls=[(2.0, 1.0, 0.3), (-1.5, 2.0, 1.2), (0.5, -2.2, 0.0), (-2.2, -1.0, 2.0)],
                   rings=[(1.8, -1.0, 1.0, 0.5), (-1.0, 1.2, 1.2, 1.0)])
NO_MOVERS = _movers(None, None, None)
# The rule that keeps slow movers first seen in never-observed space visible (no slack, claimed candidates, finer
# cells, static tracks unreported), and the same with tracks on static surfaces unreported.
UNHIDDEN = dataclasses.replace(CFG, slack=0, claimed_candidates=True, cell=0.15, min_speed=0.1)
FILTERED = dataclasses.replace(UNHIDDEN, max_surface_share=0.6)


# --------------------------------------------------------------------------------------------------- unit checks


def _spd(rng, n=4):
    a = rng.normal(size=(n, n))
    return a @ a.T + 0.1 * np.eye(n)


def test_kalman_predict_and_update_match_the_textbook_equations_in_float64():
    cfg = dataclasses.replace(CFG, accel_noise=0.7, meas_noise=0.08)
    predict = jax.jit(lambda x, p, dt: tr.cv_predict(cfg, x, p, dt))
    correct = jax.jit(lambda x, p, z: tr.cv_update(cfg, x, p, z))
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, p, dt, z = rng.normal(size=4), _spd(rng), rng.uniform(0.0, 0.5), rng.normal(size=2)
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        g = np.array([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]])
        xp, pp = f @ x, f @ p @ f.T + cfg.accel_noise**2 * g @ g.T
        h, r = np.eye(2, 4), cfg.meas_noise**2 * np.eye(2)
        s = h @ pp @ h.T + r
        k = pp @ h.T @ np.linalg.inv(s)
        xu, pu = xp + k @ (z - h @ xp), (np.eye(4) - k @ h) @ pp
        jx, jp = predict(_f(x), _f(p), _f(dt))
        np.testing.assert_allclose(jx, xp, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(jp, pp, rtol=1e-4, atol=1e-5)
        ux, up = correct(_f(xp), _f(pp), _f(z))
        np.testing.assert_allclose(ux, xu, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(up, pu, rtol=1e-3, atol=1e-5)
        np.testing.assert_allclose(up, np.swapaxes(up, 0, 1), atol=0)


def _components_brute(occ):
    """8-connected components by breadth-first search: (G, G) int labels, -1 empty."""
    lab = np.full(occ.shape, -1)
    n = 0
    for start in zip(*np.nonzero(occ)):
        if lab[start] >= 0:
            continue
        stack, lab[start] = [start], n
        while stack:
            i, j = stack.pop()
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    a, b = i + di, j + dj
                    if 0 <= a < occ.shape[0] and 0 <= b < occ.shape[1] and occ[a, b] and lab[a, b] < 0:
                        lab[a, b] = n
                        stack.append((a, b))
        n += 1
    return lab


def _same_partition(a, b):
    pairs = {(int(x), int(y)) for x, y in zip(a.ravel(), b.ravel())}
    return len(pairs) == len({x for x, _ in pairs}) == len({y for _, y in pairs})


def test_label_components_matches_brute_force_and_never_merges_when_capped():
    label = jax.jit(tr.label_components, static_argnums=1)
    rng = np.random.default_rng(1)
    for density in (0.1, 0.3, 0.45, 0.6):
        for _ in range(5):
            occ = rng.random((16, 16)) < density
            want = _components_brute(occ)
            got = np.asarray(label(jnp.asarray(occ), 256))
            assert np.all((got == 256) == ~occ)
            assert _same_partition(np.where(occ, got, -1), want)
            # Capped after 2 rounds: each label stays inside one true component.
            few = np.asarray(label(jnp.asarray(occ), 2))
            for v in np.unique(few[occ]):
                assert len(np.unique(want[few == v])) == 1


def test_detect_matches_brute_force_clusters_of_random_points():
    cfg = dataclasses.replace(CFG, grid_cells=16, cell=0.25, max_detections=64, min_points=2, max_spread=10.0,
                              min_spread=0.0, object_radius=0.0)
    detect = jax.jit(lambda p, c, o, s: tr.detect(cfg, p, c, o, s))
    rng = np.random.default_rng(2)
    for _ in range(8):
        o = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), 0.3])
        n = 120
        # Blobs plus scatter, some points outside the grid.
        centres = o[:2] + rng.uniform(-2.2, 2.2, size=(6, 2))
        xy = np.concatenate([centres[rng.integers(0, 6, n // 2)] + rng.normal(scale=0.2, size=(n // 2, 2)),
                             o[:2] + rng.uniform(-2.5, 2.5, size=(n - n // 2, 2))])
        pts = np.concatenate([xy, rng.uniform(0.2, 2.0, size=(n, 1))], -1)
        cand = rng.random(n) < 0.8
        surf = rng.random(n) < 0.4
        det = detect(_f(pts), jnp.asarray(cand), _f(o), jnp.asarray(surf))
        # Brute force: the same cells, components by search, sums in float64.
        corner = np.round(o[:2] / 0.25) * 0.25 - 8 * 0.25
        ij = np.floor((pts[:, :2] - corner) / 0.25).astype(int)
        keep = cand & np.all((ij >= 0) & (ij < 16), axis=-1)
        occ = np.zeros((16, 16), bool)
        occ[ij[keep, 0], ij[keep, 1]] = True
        lab = _components_brute(occ)
        comp = np.where(keep, lab[np.clip(ij[:, 0], 0, 15), np.clip(ij[:, 1], 0, 15)], -1)
        want = sorted(((int(np.sum(comp == c)), *pts[comp == c, :2].mean(0), surf[comp == c].mean())
                       for c in range(lab.max() + 1) if np.sum(comp == c) >= 2), key=lambda w: (-w[0], w[1]))
        valid = np.asarray(det.valid)
        got = sorted(((int(c), *xy_, sh) for c, xy_, sh in zip(np.asarray(det.count)[valid], np.asarray(det.xy)[valid],
                                                                np.asarray(det.surface)[valid])),
                     key=lambda w: (-w[0], w[1]))
        assert len(got) == len(want) and valid[:len(got)].all()
        np.testing.assert_allclose(np.array(got), np.array(want), atol=1e-4)


def test_empty_inputs_give_no_detection_no_track_and_finite_values():
    cfg = CFG
    r = 100
    det = jax.jit(lambda: tr.detect(cfg, jnp.zeros((r, 3)), jnp.zeros(r, bool), jnp.zeros(3)))()
    assert not bool(det.valid.any())
    state = tr.init_tracks(cfg)
    step = jax.jit(lambda s, t: tr.update(cfg, s, det, t))
    for t in (0.0, 0.1, 5.0):
        state = step(state, t)
    xy, vel, valid = tr.predicted(cfg, state, 6.0)
    assert not bool(valid.any()) and not bool(state.alive.any())
    for leaf in jax.tree.leaves((det, state, xy, vel)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert not bool(tr.on_tracks(cfg, state, jnp.zeros((r, 3)), jnp.ones(r, bool), 6.0).any())


@pytest.mark.parametrize("field, value", [
    ("max_tracks", 0), ("max_detections", 1.5), ("cell", 0.0), ("grid_cells", 2), ("label_iters", 0),
    ("min_points", 0), ("max_spread", -1.0), ("z_band", (2.0, 1.0)), ("z_band", (0.0,)), ("gate", 0.0),
    ("accel_noise", float("nan")), ("meas_noise", -0.1), ("init_vel_std", 0.0), ("confirm_hits", True),
    ("tentative_coast", 0.0), ("max_coast", float("inf")), ("object_radius", -0.3), ("merge_distance", -1.0),
    ("claim_margin", float("nan")), ("explain_logodds", float("inf")), ("surface_slack", -1), ("surface_gain", 0.0),
    ("surface_gain", 1.5), ("max_surface_share", -0.1), ("max_surface_share", 1.1),
])
def test_bad_config_values_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"TrackerConfig\.{field} "):
        tr.TrackerConfig(**{field: value})


def test_running_surface_share_gates_reporting():
    """One track fed a detection every 0.1 s moving at 0.5 m/s along x: its running share starts at
    its first detection's share and moves by surface_gain towards each later one; it is reported exactly while
    confirmed and the share is at most max_surface_share."""
    cfg = dataclasses.replace(CFG, confirm_hits=2, min_speed=0.0, surface_gain=0.5, max_surface_share=0.6)
    step = jax.jit(lambda s, d, t: tr.update(cfg, s, d, t))
    d = cfg.max_detections
    state, want = tr.init_tracks(cfg), None
    for i, share in enumerate((1.0, 1.0, 0.0, 0.0, 1.0, 0.0)):
        xy = jnp.zeros((d, 2)).at[0].set(_f([0.05 * i, 0.0]))
        det = tr.Detections(xy, jnp.arange(d) == 0, jnp.where(jnp.arange(d) == 0, 10, 0), jnp.zeros(d),
                            jnp.zeros(d).at[0].set(share))
        state = step(state, det, 0.1 * i)
        want = share if want is None else want + 0.5 * (share - want)
        assert int(state.alive.sum()) == 1
        k = int(np.flatnonzero(np.asarray(state.alive))[0])
        assert float(state.surface[k]) == pytest.approx(want, abs=1e-6)
        reported = bool(tr.predicted(cfg, state, 0.1 * i)[2][k])
        assert reported == (i >= 1 and want <= 0.6), (i, want)


def test_config_is_hashable():
    assert hash(CFG) == hash(tr.TrackerConfig(max_tracks=8, max_detections=8))


# ------------------------------------------------------------------------------------------------- centroid bias


@pytest.mark.parametrize("sensor", [LIDAR, CAMERA], ids=["lidar", "camera"])
def test_centroid_bias_of_a_scanned_cylinder(sensor):
    """The returns of a lone 0.3 m cylinder 1 to 4 m away lie on average centroid_bias(r, d) nearer the sensor than
    its axis (mean over bearings within 0.01 m, measured at most 0.004 m; single scans within 0.045 m, measured
    0.038 m), which tends to pi r / 4 = 0.236 m, not 2 r / pi = 0.191 m (at least 0.03 m off at every distance);
    the corrected detection lies within 0.06 m of the axis (measured at most 0.046 m)."""
    assert float(tr.centroid_bias(0.3, 1e4)) == pytest.approx(np.pi * 0.3 / 4, abs=1e-3)
    assert float(tr.centroid_bias(0.0, 2.0)) == 0.0
    pos, rot = jnp.asarray([0.0, 0.0, ROBOT_Z]), jnp.eye(3)
    origin = np.asarray(pos + rot @ _f(sensor.offset))

    @jax.jit
    def one(xy):
        pc = raycast.scan(sensor, _scene(_statics(), xy[None], jnp.ones(1, bool)), pos, rot)
        pts = pos + pc.points
        cand = tr.candidates(CFG, pts, pc.hit, pc.cls != MOVER)
        return pts, cand, tr.detect(CFG, pts, cand, _f(origin))

    for d in (1.0, 2.0, 3.0, 4.0):
        want = float(tr.centroid_bias(0.3, d))
        offsets = []
        for bearing in np.linspace(-0.4, 0.4, 9):
            c = origin[:2] + d * np.array([np.cos(bearing), np.sin(bearing)])
            pts, cand, det = one(_f(c))
            near = np.asarray(pts)[np.asarray(cand), :2].mean(0)
            offsets.append((c - near) @ (c - origin[:2]) / d)
            assert int(det.valid.sum()) == 1
            assert np.linalg.norm(np.asarray(det.xy[0]) - c) <= 0.06
        assert np.mean(offsets) == pytest.approx(want, abs=0.01)
        assert np.max(np.abs(np.array(offsets) - want)) <= 0.045
        assert abs(np.mean(offsets) - 2 * 0.3 / np.pi) >= 0.03


# ---------------------------------------------------------------------------------------------- simulated movers


@pytest.mark.parametrize("robot", ["rest", "driving"])
@pytest.mark.parametrize("sensor", [LIDAR, CAMERA], ids=["lidar", "camera"])
def test_tracks_simulated_movers(sensor, robot):
    """Two straight movers (0.5 m/s) and one turning (0.6 m/s on a 1 m circle) for the LiDAR, one straight
    (0.4 m/s) and one turning (0.5 m/s on a 0.6 m circle) for the camera, 5 s at 10 Hz from an empty map, the
    robot at rest or driving (0.2 m/s, turning). Checked while a mover is wholly in view, >= 1 m away (measured
    over the four runs in brackets):

    - from 1.5 s on, at least 80 % of such mover-ticks have a confirmed track (missing 0 to 9 of 40 to 150);
    - position error <= 0.18 m once the track is 0.5 s old (0.12 to 0.13 m), <= 0.1 m once 1.5 s old (0.07 m);
    - velocity error <= 0.4 m/s once the track is 1 s old (0.24 to 0.33), <= 0.25 m/s once 1.5 s old (0.11 to
      0.20);
    - no confirmed track farther than 1 m from every mover (none).

    The errors of young tracks are the start-up transient of the map rule: movers first seen in never-observed
    space are marked into the map and detected only by their part that moves into observed free space, so young
    tracks follow a partial, sliding cluster (compare the next test).
    """
    cam = isinstance(sensor, raycast.DepthCamera)
    h = _run(sensor, CAMERA_MOVERS if cam else LIDAR_MOVERS, (CAMERA_ROBOTS if cam else LIDAR_ROBOTS)[robot], 5.0)
    pe, ve, age, false = _errors(h)
    view = _in_view(h, sensor)
    late = view & (h["t"][:, None] >= 1.5)
    assert late.sum() >= 30
    assert np.sum(late & np.isnan(pe)) <= 0.2 * late.sum()
    assert np.nanmax(np.where(view & (age >= 0.5), pe, np.nan)) <= 0.18
    assert np.nanmax(np.where(view & (age >= 1.5), pe, np.nan)) <= 0.1
    assert np.nanmax(np.where(view & (age >= 1.0), ve, np.nan)) <= 0.4
    assert np.nanmax(np.where(view & (age >= 1.5), ve, np.nan)) <= 0.25
    assert false.sum() == 0


def test_movers_appearing_in_observed_free_space_are_tracked_at_once():
    """The LiDAR scenario, robot driving, with the movers appearing at 1 s in space the map has seen free: every
    mover in view has a confirmed track from 1.3 s on, within 0.08 m and 0.25 m/s from 0.2 s of age (measured
    0.044 m, 0.152 m/s)."""
    def late(t):
        xy, vel, valid = LIDAR_MOVERS(t)
        return (xy, vel, valid) if t >= 1.0 else (xy + 50.0, vel, np.zeros_like(valid))

    h = _run(LIDAR, late, LIDAR_ROBOTS["driving"], 3.0)
    pe, ve, age, false = _errors(h)
    view = _in_view(h, LIDAR)
    assert not np.any(view & (h["t"][:, None] >= 1.3) & np.isnan(pe))
    assert np.nanmax(np.where(view & (age >= 0.2), pe, np.nan)) <= 0.08
    assert np.nanmax(np.where(view & (age >= 0.2), ve, np.nan)) <= 0.25
    assert false.sum() == 0


@pytest.mark.parametrize("cfg", [CFG, FILTERED], ids=["default", "filtered"])
@pytest.mark.parametrize("sensor", [LIDAR, CAMERA], ids=["lidar", "camera"])
def test_static_clutter_makes_few_false_tracks(sensor, cfg):
    """Four walls and two rings, no mover, 5 s from an empty map, robot at rest and driving: at most one reported
    (confirmed and moving, so false) track per run, reported for at most 25 of its 51 ticks (FILTERED, measured:
    LiDAR driving 1 track for 7 ticks, camera driving 1 for 7, none at rest). Without the surface share (UNHIDDEN)
    the LiDAR driving run reports more than one (measured: 10 tracks on 129 ticks, sliding along the walls)."""
    for name, robot in (CAMERA_ROBOTS if isinstance(sensor, raycast.DepthCamera) else LIDAR_ROBOTS).items():
        h = _run(sensor, NO_MOVERS, robot, 5.0, statics=CLUTTER, cfg=cfg)
        ids = np.unique(h["ids"][h["reported"]])
        assert len(ids) <= 1 and h["reported"].sum() <= 25
        if cfg is FILTERED and sensor is LIDAR and name == "driving":
            h = _run(sensor, NO_MOVERS, robot, 5.0, statics=CLUTTER, cfg=UNHIDDEN)
            assert len(np.unique(h["ids"][h["reported"]])) > 1


def test_mover_leaving_the_view_coasts_dies_and_is_reborn():
    """The camera at rest and one mover turning on a 0.6 m circle, appearing at 0.5 s in view (in space the map
    has seen free): it leaves the view and comes back after more than ``max_coast``. Its track, confirmed while
    in view, coasts (stays confirmed) until max_coast after its last detection, is then deleted, and a new track
    (a new id) is confirmed within 0.5 s of the mover's return."""
    path = _turning([1.5, 1.0], 0.6, 0.5, -1.0)
    h = _run(CAMERA, _movers(None, None, lambda t: path(t) if t >= 0.5 else (np.array([50.0, 50.0]), np.zeros(2))),
             CAMERA_ROBOTS["rest"], 7.5)
    view = _in_view(h, CAMERA)[:, 2]
    t = h["t"]
    gone = np.flatnonzero(view[:-1] & ~view[1:])[0] + 1  # first tick out of view
    back = gone + np.flatnonzero(view[gone:])[0]
    assert t[back] - t[gone] > CFG.max_coast + 0.1
    first = h["ids"][gone - 1][h["confirmed"][gone - 1]]
    assert len(first) == 1
    first = first[0]
    alive = np.array([first in h["ids"][i][h["confirmed"][i]] for i in range(len(t))])
    last = np.flatnonzero(alive)[-1]
    slot = int(np.flatnonzero(h["ids"][last] == first)[0])
    coast = t[last] - h["t_update"][last, slot]  # how long it went on without a detection
    assert CFG.max_coast - 0.11 <= coast <= CFG.max_coast + 0.01
    assert np.all(h["seen"][last - 5:last + 1, 2] == 0)  # coasting out of view
    assert not alive[last + 1:].any() and last < back
    later = [set(h["ids"][i][h["confirmed"][i]]) for i in range(back, min(back + 6, len(t)))]
    assert any(ids and first not in ids for ids in later)
    assert all(first not in ids for ids in later)



def test_slow_movers_seen_from_start_up_are_tracked_despite_their_own_marks():
    """Regression: two slow movers (0.2 m/s and 0.42 m/s) in view from the first scan, LiDAR at rest, 6 s from an
    empty map. Their first returns land in never-observed voxels and mark the map; the default rule (``slack`` 1,
    ``claimed_candidates`` off) then explains every later return by those marks or their neighbours and leaves
    them untracked (measured: 83 of 102 mover-ticks from 1 s on without a track). With UNHIDDEN, from 1.5 s on, at least
    90 % of their in-view ticks have a reported track (measured: all; FILTERED, reporting later while the movers
    are next to their own marks: 92 %), within 0.1 m (measured 0.06 m) and 0.25 m/s (measured 0.16 m/s) once the
    track is 1 s old."""
    movers = _movers(_straight([2.0, -1.0], [0.0, 0.2]), _straight([-1.5, 0.5], [-0.3, 0.3]), None)
    for cfg, ok in ((UNHIDDEN, True), (FILTERED, True), (CFG, False)):
        h = _run(LIDAR, movers, _at_rest(), 6.0, cfg=cfg)
        pe, ve, age, false = _errors(h)
        late = _in_view(h, LIDAR) & (h["t"][:, None] >= 1.5)
        assert late.sum() >= 80
        tracked = np.sum(late & ~np.isnan(pe)) / late.sum()
        if not ok:  # the scenario exercises the failure it guards against
            assert tracked < 0.5
            continue
        assert tracked >= 0.9
        view = _in_view(h, LIDAR)
        assert np.nanmax(np.where(view & (age >= 1.0), pe, np.nan)) <= 0.1
        assert np.nanmax(np.where(view & (age >= 1.0), ve, np.nan)) <= 0.25
        assert false.sum() == 0


def test_jit_vmap_over_worlds_equals_single_calls():
    """Three worlds (different mover placements), 8 ticks of the camera pipeline: vmap of the step equals the
    single-world steps."""
    step = _step_fn(CAMERA)
    batched = jax.jit(jax.vmap(step, in_axes=(0, 0, None, None, None, None, 0, None)))
    single = _jit_step(CAMERA)
    shifts = np.array([[0.0, 0.0], [0.3, -0.2], [-0.2, 0.4]])
    states = jax.tree.map(lambda a: jnp.stack([a] * 3), tr.init_tracks(CFG))
    maps = jax.tree.map(lambda a: jnp.stack([a] * 3), lm.empty_map(MAP, jnp.zeros(3)))
    ref = [(tr.init_tracks(CFG), lm.empty_map(MAP, jnp.zeros(3))) for _ in range(3)]
    statics = _statics()
    for i in range(8):
        valid = jnp.asarray(CAMERA_MOVERS(0.0)[2] & (i >= 2))  # the movers appear at 0.2 s, in observed free space
        t = i * DT
        xy = CAMERA_MOVERS(t)[0][None] + np.pad(shifts, ((0, 0), (0, 0)))[:, None]
        pos, yaw = CAMERA_ROBOTS["driving"](t)
        states, maps, dets, _ = batched(states, maps, _f(t), _f(pos), _f(yaw), statics, _f(xy), valid)
        for w in range(3):
            s, m, d, _ = single(*ref[w], _f(t), _f(pos), _f(yaw), statics, _f(xy[w]), valid)
            ref[w] = (s, m)
            for a, b in zip(jax.tree.leaves((s, d)), jax.tree.leaves(jax.tree.map(lambda a, w=w: a[w], (states, dets)))):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)
    assert bool(states.alive.any())
