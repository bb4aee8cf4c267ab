"""Every completion network as the closed loop's perception: a scan in, obstacle voxels of the network's grid out."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.loop import config as loop_config
from omega_jax.loop import perception
from omega_jax.mapping import local_map
from omega_jax.sim import robot, worlds
from omega_jax.ssc import kitti, registry


@pytest.mark.parametrize("name", sorted(registry.MODELS))
def test_every_network_predicts_obstacles_from_a_scan(name):
    """Random weights (what the loop falls back to): the outputs have the grid's shape, are finite, and obstacle
    voxels are exactly those whose arg-max class is an obstacle class."""
    net = perception.random_perception(name)
    rng = np.random.default_rng(0)
    pts = jnp.asarray(np.stack([rng.uniform(0.5, 6.0, 400), rng.uniform(-3.0, 3.0, 400), rng.uniform(0.0, 1.5, 400)], -1),
                      jnp.float32)
    cls = jnp.full(400, worlds.CLASS_NAMES.index("wall"))
    inputs = perception.network_inputs(net.config, pts, jnp.ones(400, bool), cls, jnp.zeros(3), jnp.asarray(0.0), 0.1)
    batch = jax.tree.map(lambda a: a[None], inputs)
    obstacle, finite = jax.jit(lambda s, *b: perception.predict_obstacles(net, s, *b))(net.state, *batch)
    assert obstacle.shape == (1, *net.config.grid_shape) and obstacle.dtype == jnp.bool_ and bool(finite[0])
    logits = net.logits(net.state, *batch)
    expected = perception.obstacle_classes(logits.shape[-1])[np.asarray(jnp.argmax(logits, -1))]
    np.testing.assert_array_equal(np.asarray(obstacle), expected)
    assert int(batch[1].sum()) > 100  # most points lie in the grid
    # With a threshold: the softmax mass of the obstacle classes, computed here in float64.
    z = np.asarray(logits, np.float64)
    prob = np.exp(z - z.max(-1, keepdims=True))
    mass = (prob * perception.obstacle_classes(z.shape[-1])).sum(-1) / prob.sum(-1)
    threshold = float(np.median(mass))
    sure, _ = jax.jit(lambda s, *b: perception.predict_obstacles(net, s, *b, threshold=threshold))(net.state, *batch)
    near = np.abs(mass - threshold) < 1e-5
    assert near.mean() < 0.1 and 0.3 < (mass >= threshold).mean() < 0.7
    np.testing.assert_array_equal(np.asarray(sure)[~near], (mass >= threshold)[~near])


def test_without_movers_the_moving_classes_are_not_obstacles():
    """movers=False: a voxel is an obstacle exactly when its arg-max class is a static obstacle class, so voxels
    whose arg-max is a vehicle or a person drop out and no others change."""
    net = perception.random_perception("occmamba")
    rng = np.random.default_rng(1)
    pts = jnp.asarray(rng.uniform([0.5, -3.0, 0.0], [6.0, 3.0, 1.5], (400, 3)), jnp.float32)
    movers = jnp.full(400, worlds.CLASS_NAMES.index("mover"))
    inputs = perception.network_inputs(net.config, pts, jnp.ones(400, bool), movers, jnp.zeros(3), jnp.asarray(0.0), 0.1)
    batch = jax.tree.map(lambda a: a[None], inputs)
    every, _ = perception.predict_obstacles(net, net.state, *batch)
    static, _ = perception.predict_obstacles(net, net.state, *batch, movers=False)
    arg = np.asarray(jnp.argmax(net.logits(net.state, *batch), -1))
    names = kitti.load_label_config().class_names
    moving = np.isin(arg, [names.index(n) for n in perception.MOVER_CLASSES])
    assert moving.any() and (~moving & np.asarray(every)).any()
    np.testing.assert_array_equal(np.asarray(static), np.asarray(every) & ~moving)


@pytest.mark.parametrize("shipped", ["PRETRAINED", "PRETRAINED_CAMERA"])
def test_the_shipped_networks_load_and_see_a_wall(shipped):
    """load_perception() without a checkpoint gives the shipped tiny OccMamba (PRETRAINED), ``checkpoint``
    the camera-trained one. On a scan of a wall 3 m ahead across a floor each marks the wall's voxels as
    obstacles and neither the floor nor the open air before the wall (random weights mark most of the grid)."""
    path = getattr(perception, shipped)
    if not path.exists():
        pytest.skip(f"{path}: the shipped checkpoint is not in this checkout")
    net = perception.load_perception("occmamba", None if shipped == "PRETRAINED" else path)
    assert net.source == str(path) and net.config.grid_shape == (32, 32, 16)
    rng = np.random.default_rng(0)
    n = 3000
    wall = np.stack([3.0 + rng.normal(0, 0.01, n), rng.uniform(-2.5, 2.5, n), rng.uniform(0.0, 1.5, n)], -1)
    floor = np.stack([rng.uniform(0.5, 2.9, n), rng.uniform(-2.5, 2.5, n), np.zeros(n)], -1)
    cls = np.r_[np.full(n, worlds.CLASS_NAMES.index("wall")), np.full(n, worlds.CLASS_NAMES.index("floor"))]
    inputs = perception.network_inputs(net.config, jnp.asarray(np.concatenate([wall, floor]), jnp.float32),
                                       jnp.ones(2 * n, bool), jnp.asarray(cls), jnp.zeros(3), jnp.asarray(0.0), 0.1)
    batch = jax.tree.map(lambda a: a[None], inputs)
    obstacle, finite = jax.jit(lambda s, *b: perception.predict_obstacles(net, s, *b))(net.state, *batch)
    obstacle, hit = np.asarray(obstacle[0]), np.asarray(inputs[2]) > 0
    assert bool(finite[0])
    ix = np.arange(32)[:, None, None]
    iz = np.arange(16)[None, None, :]
    wall_voxels = hit & (abs(ix - 3.0 / net.config.voxel_size) <= 1) & (iz >= 1)
    floor_voxels = hit & (ix < 13) & (iz == np.argwhere(hit)[:, 2].min())
    air_before = ~hit & (ix < 13) & (iz >= 4) & (iz <= 8)
    assert wall_voxels.sum() > 100 and floor_voxels.sum() > 100
    assert obstacle[wall_voxels].mean() > 0.9
    assert obstacle[floor_voxels].mean() < 0.1 and obstacle[air_before].mean() < 0.05


def test_perception_grid_round_trip():
    """A point cloud voxelised into the network grid and that grid looked up at the local map's voxel centres
    marks the map voxels holding the points (robot turned 90 degrees: the frames are applied both ways)."""
    net_cfg = types.SimpleNamespace(**perception.GRID)  # the grid fields of a network config; no network is built
    pos, yaw, wheel = jnp.array([1.0, 2.0, 0.1]), jnp.asarray(np.pi / 2), 0.1
    pts = jnp.array([[1.05, 4.05, 0.55], [0.55, 3.05, 1.32], [1.0, 0.0, 0.5]])  # the last is behind the robot
    points, mask, occ = perception.network_inputs(net_cfg, pts, jnp.ones(3, bool), jnp.array([2, 3, 2]), pos, yaw, wheel)
    np.testing.assert_array_equal(np.asarray(mask), [True, True, False])
    assert int(occ.sum()) == 2 and np.all(np.asarray(points[2]) == 0)
    mcfg = loop_config.MAP
    m = local_map.empty_map(mcfg, pos.at[2].set(0.0))
    marked, covered = perception.to_local_map(net_cfg, mcfg, m, occ.astype(bool), pos, yaw, wheel)
    flat, inside = local_map.voxel_index(mcfg, m, pts[:2])
    assert bool(jnp.all(inside)) and bool(jnp.all(marked.ravel()[flat]))
    # One 0.2 m voxel alone: 2 x 2 map centres across, 1 up (the centres on its floor and top face are ties: free).
    assert int(marked.sum()) == 2 * 4
    # The footprint: map voxels whose centres, in the virtual LiDAR frame (numpy: turned back by -yaw about the
    # sensor), fall in the network's box; here the half of the map ahead of the robot (+y), floor to top.
    c = np.asarray(local_map.voxel_centres(mcfg, m)).reshape(-1, 3)
    sensor = np.array([*(np.asarray(pos[:2]) + np.array([[0.0, -1.0], [1.0, 0.0]]) @ robot.LIDAR_OFFSET[:2]),
                       wheel + robot.LIDAR_OFFSET[2]])
    d = c - sensor
    local = np.stack([d[:, 1], -d[:, 0], d[:, 2]], axis=1)  # rotation by -90 degrees
    lo = np.asarray(net_cfg.origin)
    hi = lo + np.asarray(net_cfg.grid_shape) * net_cfg.voxel_size
    box = np.all((local >= lo) & (local < hi), axis=1)
    near_face = perception.FACE_TIE * net_cfg.voxel_size + 1e-4  # centres on (or within a tie of) a face
    clear = np.min(np.abs(np.concatenate([local - lo, local - hi], axis=1)), axis=1) > near_face
    np.testing.assert_array_equal(np.asarray(covered).ravel()[clear], box[clear])  # round either way in float32
    assert clear.mean() > 0.95
    assert 0.4 < box.mean() < 0.6 and not np.asarray(marked).ravel()[~box].any()
    obstacle = perception.obstacle_classes(20)
    assert not obstacle[0] and not obstacle[9] and obstacle[13] and obstacle[14] and obstacle[5]
    static = perception.obstacle_classes(20, movers=False)  # SemanticKITTI's 1-8: vehicles and people
    np.testing.assert_array_equal(static, obstacle & (np.arange(20) > 8))


def _map_obstacles_by_faces(net_cfg, centres, obstacle, pos, yaw, wheel):
    """numpy float64 reference of ``to_local_map``'s rule: a map centre's grid voxel, or, on a grid voxel's face
    (within 1e-6 voxels), both voxels beside it (an obstacle only if every one is); and which centres lie within
    1e-6..2 FACE_TIE voxels of a face (where float32 may decide either way)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    origin = np.array([pos[0], pos[1], wheel + robot.LIDAR_OFFSET[2]]) + rot @ np.array([*robot.LIDAR_OFFSET[:2], 0.0])
    u = ((centres - origin) @ rot - np.asarray(net_cfg.origin)) / net_cfg.voxel_size
    gap = np.abs(u - np.round(u))
    on_face = gap < 1e-6
    ambiguous = np.any((gap >= 1e-6) & (gap <= 2 * perception.FACE_TIE), axis=-1)
    shape = np.asarray(net_cfg.grid_shape)
    want = np.ones(u.shape[:-1], bool)
    for lo_side in np.ndindex(2, 2, 2):
        ijk = np.where(on_face, np.round(u) - np.asarray(lo_side), np.floor(u)).astype(int)
        inside = np.all((ijk >= 0) & (ijk < shape), axis=-1)
        ijk = np.clip(ijk, 0, shape - 1)
        want &= inside & obstacle[ijk[..., 0], ijk[..., 1], ijk[..., 2]]
    return want, ambiguous


@pytest.mark.parametrize("seed", range(3))
def test_map_lookup_splits_ties_at_grid_faces_the_same_everywhere(seed):
    """``to_local_map`` against the float64 reference on a random obstacle grid at a random pose of a robot on
    its wheels (so every other map centre lies on a grid face in z), and unchanged when the pose moves by 1e-5 m
    or 1e-6 rad (the last bits of rounding): one answer on every device."""
    net_cfg = types.SimpleNamespace(**perception.GRID)
    rng = np.random.default_rng(seed)
    obstacle = rng.random(net_cfg.grid_shape) < 0.5
    mcfg = loop_config.MAP
    wheel = 0.1
    pos = np.array([*rng.uniform(-5, 5, 2), wheel])
    yaw = float(rng.uniform(-np.pi, np.pi)) if seed else 0.0  # seed 0: axis-aligned, faces in x and y too
    m = local_map.empty_map(mcfg, jnp.asarray(pos).at[2].set(0.0))
    centres = np.asarray(local_map.voxel_centres(mcfg, m), np.float64)
    want, ambiguous = _map_obstacles_by_faces(net_cfg, centres, obstacle, pos, yaw, wheel)
    lookup = jax.jit(lambda p, y: perception.to_local_map(net_cfg, mcfg, m, jnp.asarray(obstacle), p, y, wheel)[0])
    got = np.asarray(lookup(jnp.asarray(pos, jnp.float32), jnp.asarray(yaw, jnp.float32)))
    assert want.sum() > 1000 and ambiguous.mean() < 0.2
    np.testing.assert_array_equal(got[~ambiguous], want[~ambiguous])
    for dp, dy in ((1e-5, 0.0), (-1e-5, 1e-6), (0.0, -1e-6)):
        moved = np.asarray(lookup(jnp.asarray(pos + dp, jnp.float32), jnp.asarray(yaw + dy, jnp.float32)))
        np.testing.assert_array_equal(moved[~ambiguous], got[~ambiguous])


def test_oracle_obstacles_are_the_true_scene_in_the_networks_grid():
    """The oracle completion in a walled room, robot at yaw 0: a grid voxel is an obstacle exactly where its cube
    overlaps a wall (a brute-force box overlap test, checked on the voxels whose overlap does not hinge on a wall's
    edge), and nowhere else; the excluded class drops them all."""
    from scenes import box_room

    scene = box_room(2.0, 2.0)
    grid, wheel = perception.ORACLE_GRID, 0.1
    pos, yaw = jnp.array([0.0, 0.0, wheel]), jnp.asarray(0.0)
    got = np.asarray(jax.jit(lambda: perception.oracle_obstacles(grid, scene, pos, yaw, wheel))())
    sensor = np.array([robot.LIDAR_OFFSET[0], robot.LIDAR_OFFSET[1], wheel + robot.LIDAR_OFFSET[2]])
    ijk = np.stack(np.meshgrid(*(np.arange(n) for n in grid.grid_shape), indexing="ij"), -1).reshape(-1, 3)
    centres = sensor + np.asarray(grid.origin) + (ijk + 0.5) * grid.voxel_size
    h = grid.voxel_size / 2
    want = np.zeros(len(centres), bool)
    clear_cut = np.ones(len(centres), bool)
    for b, s in zip(np.asarray(scene.box.pos), np.asarray(scene.box.size)):
        gap = np.abs(centres - b) - s  # per axis: > 0 outside the box's slab
        overlap = np.all(gap <= h, axis=1)
        want |= overlap
        near = np.all(gap <= 3 * h, axis=1)
        clear_cut &= ~near | (np.sum(gap > 1e-6, axis=1) <= 1)  # near a wall only by one face
    got = got.reshape(-1)
    assert want.sum() > 100 and clear_cut.mean() > 0.9
    np.testing.assert_array_equal(got[clear_cut], want[clear_cut])
    none = perception.oracle_obstacles(grid, scene, pos, yaw, wheel, exclude_class=int(scene.box.cls[0]))
    assert not np.asarray(none).any()
