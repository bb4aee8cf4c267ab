"""Local log-odds map: hits, free space, unknown, clamping, re-centring, the query-based prediction hook."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.mapping import local_map as lm

CFG = lm.MapConfig(shape=(40, 40, 20), resolution=0.1, z_min=-1.0, max_range=3.0)
CENTRE = jnp.array([0.03, -0.02, 1.0])


def _scan(n=64, wall_x=1.5):
    """Horizontal rays from CENTRE hitting a wall at x = wall_x (those pointing forward) or returning nothing."""
    az = np.linspace(-np.pi, np.pi, n, endpoint=False)
    dirs = np.stack([np.cos(az), np.sin(az), np.zeros(n)], -1)
    with np.errstate(divide="ignore"):
        dist = np.where(np.cos(az) > 0.7, (wall_x - float(CENTRE[0])) / np.cos(az), np.inf)
    return jnp.asarray(dirs, jnp.float32), jnp.asarray(dist, jnp.float32)


@pytest.fixture(scope="module")
def integrate():
    return jax.jit(lambda m, o, d, r: lm.integrate(CFG, m, o, d, r))


def test_hits_are_occupied_ray_space_free_and_the_rest_unknown(integrate):
    m0 = lm.empty_map(CFG, CENTRE)
    dirs, dist = _scan()
    m = integrate(m0, CENTRE, dirs, dist)
    hit = np.isfinite(np.asarray(dist))
    ends = np.asarray(CENTRE) + np.asarray(dirs) * np.where(hit, np.asarray(dist), 0)[:, None]
    assert np.all(np.asarray(lm.query(CFG, m, jnp.asarray(ends[hit]))))
    assert float(m.logodds.max()) == pytest.approx(CFG.hit)
    # Points well inside the ray segments are free; points behind the wall were never seen.
    mid = np.asarray(CENTRE) + np.asarray(dirs) * np.where(hit, np.asarray(dist) * 0.5, 1.5)[:, None]
    flat, inside = lm.voxel_index(CFG, m, jnp.asarray(mid))
    assert np.all(np.asarray(inside))
    assert np.all(np.asarray(m.logodds).ravel()[np.asarray(flat)] == pytest.approx(CFG.miss))
    behind = np.asarray(CENTRE) + np.array([1.75 - float(CENTRE[0]), 0, 0])
    flat, _ = lm.voxel_index(CFG, m, jnp.asarray(behind))
    assert not bool(np.asarray(m.observed).ravel()[int(flat)])
    above = np.asarray(CENTRE) + np.array([0, 0, 0.5])
    assert not bool(np.asarray(lm.query(CFG, m, jnp.asarray(above))))
    # Only voxels on the rays changed; the rest is unknown.
    assert 0 < int(m.observed.sum()) < 0.05 * np.prod(CFG.shape)
    assert np.all(np.asarray(m.logodds)[~np.asarray(m.observed)] == 0)


def test_unmarked_returns_clear_their_rays_only(integrate):
    """A return with mark False (a tracked mover) frees its ray as a marked one does and leaves its end voxel
    unknown."""
    dirs, dist = _scan()
    hit = np.isfinite(np.asarray(dist))
    mark = jnp.asarray(np.arange(len(hit)) % 2 == 0)
    m0 = lm.empty_map(CFG, CENTRE)
    marked = integrate(m0, CENTRE, dirs, dist)
    m = jax.jit(lambda m, o, d, r, k: lm.integrate(CFG, m, o, d, r, k))(m0, CENTRE, dirs, dist, mark)
    ends = np.asarray(CENTRE) + np.asarray(dirs) * np.where(hit, np.asarray(dist), 0)[:, None]
    flat, _ = lm.voxel_index(CFG, m, jnp.asarray(ends))
    end_voxel = np.zeros(np.prod(CFG.shape), bool)
    end_voxel[np.asarray(flat)[hit & np.asarray(mark)]] = True
    unmarked_only = np.zeros_like(end_voxel)
    unmarked_only[np.asarray(flat)[hit & ~np.asarray(mark)]] = True
    unmarked_only &= ~end_voxel
    assert unmarked_only.sum() > 5
    lo, lo0 = np.asarray(m.logodds).ravel(), np.asarray(marked.logodds).ravel()
    assert np.all(lo[end_voxel] == pytest.approx(CFG.hit))
    assert np.all(lo[unmarked_only] == 0) and not np.asarray(m.observed).ravel()[unmarked_only].any()
    # Everywhere else (the free rays) the map is the fully marked scan's.
    rest = ~end_voxel & ~unmarked_only
    np.testing.assert_array_equal(lo[rest], lo0[rest])


def test_repeated_scans_clamp(integrate):
    m = lm.empty_map(CFG, CENTRE)
    dirs, dist = _scan()
    for _ in range(6):
        m = integrate(m, CENTRE, dirs, dist)
    assert float(m.logodds.max()) == pytest.approx(CFG.clamp[1])
    assert float(m.logodds.min()) == pytest.approx(CFG.clamp[0])


def test_recenter_moves_content_with_the_world(integrate):
    m = integrate(lm.empty_map(CFG, CENTRE), CENTRE, *_scan())
    moved = lm.recenter(CFG, m, CENTRE + jnp.array([0.5, -0.3, 0.2]))
    pts = lm.voxel_centres(CFG, m).reshape(-1, 3)
    flat, inside = lm.voxel_index(CFG, moved, pts)
    before = np.asarray(m.logodds).ravel()
    after = np.asarray(moved.logodds).ravel()[np.asarray(flat)]
    inside = np.asarray(inside)
    np.testing.assert_array_equal(after[inside], before[inside])  # same world point, same evidence
    assert inside.mean() < 1 and inside.mean() > 0.5
    # Cells that entered the map are unknown.
    back = lm.voxel_centres(CFG, moved).reshape(-1, 3)
    _, was_inside = lm.voxel_index(CFG, m, back)
    assert np.all(np.asarray(moved.logodds).ravel()[~np.asarray(was_inside)] == 0)
    assert np.all(~np.asarray(moved.observed).ravel()[~np.asarray(was_inside)])


def test_completed_voxels_accumulate_move_with_the_map_and_count_as_known(integrate):
    """Each network run's grid adds to ``completed`` (its predictions may be replaced, its coverage stays);
    ``known`` is observed or completed; re-centring carries completed voxels with the world like the evidence."""
    m = integrate(lm.empty_map(CFG, CENTRE), CENTRE, *_scan())
    assert not np.asarray(m.completed).any()
    first = jnp.zeros(CFG.shape, bool).at[:10].set(True)
    second = jnp.zeros(CFG.shape, bool).at[30:40].set(True)
    cfg = dataclasses.replace(CFG, prediction_life=1)
    both = lm.mark_predicted(cfg, lm.mark_predicted(cfg, m, first, first), jnp.zeros(CFG.shape, bool), second)
    np.testing.assert_array_equal(np.asarray(both.completed), np.asarray(first | second))
    np.testing.assert_array_equal(np.asarray(lm.known(both)), np.asarray(first | second | m.observed))
    assert not np.asarray(lm.occupied(both))[np.asarray(first & ~m.observed)].any()  # replaced, still known
    moved = lm.recenter(CFG, both, CENTRE + jnp.array([0.5, -0.3, 0.2]))
    pts = lm.voxel_centres(CFG, both).reshape(-1, 3)
    flat, inside = lm.voxel_index(CFG, moved, pts)
    inside = np.asarray(inside)
    np.testing.assert_array_equal(np.asarray(moved.completed).ravel()[np.asarray(flat)][inside],
                                  np.asarray(both.completed).ravel()[inside])
    assert np.asarray(moved.completed).sum() < np.asarray(both.completed).sum()


def test_predicted_voxels_fill_only_unobserved_space_until_observed(integrate):
    dirs, dist = _scan()
    m = integrate(lm.empty_map(CFG, CENTRE), CENTRE, dirs, dist)
    pred = jnp.ones(CFG.shape, bool)  # the network claims everything is occupied
    marked = lm.mark_predicted(CFG, m, pred)
    observed = np.asarray(m.observed)
    np.testing.assert_array_equal(np.asarray(marked.logodds)[observed], np.asarray(m.logodds)[observed])
    assert np.all(np.asarray(marked.logodds)[~observed] == CFG.predicted)
    assert np.all(np.asarray(lm.occupied(marked))[~observed])
    # A later observation of a predicted voxel replaces the prediction instead of adding to it.
    dirs_up = jnp.asarray([[0.0, 0.0, 1.0]])
    again = integrate(marked, CENTRE, dirs_up, jnp.asarray([0.8]))
    flat, _ = lm.voxel_index(CFG, again, CENTRE + jnp.array([0.0, 0.0, 0.4]))
    assert float(again.logodds.ravel()[flat]) == pytest.approx(CFG.miss)


@pytest.mark.parametrize("life", [0, 1, 2, 3, 7])
def test_predictions_last_their_life_in_runs_but_observations_stay(integrate, life):
    """Reference: a voxel is occupied after run k iff it is unobserved and some run j <= k with k - j < life (any
    j for life 0) predicted it; observed voxels keep their evidence throughout."""
    dirs, dist = _scan()
    m = integrate(lm.empty_map(CFG, CENTRE), CENTRE, dirs, dist)
    observed = np.asarray(m.observed)
    rng = np.random.default_rng(life)
    runs = [rng.random(CFG.shape) < 0.3 for _ in range(9)]
    cfg = dataclasses.replace(CFG, prediction_life=life)
    mark = jax.jit(lambda m, p: lm.mark_predicted(cfg, m, p))
    for k, pred in enumerate(runs):
        m = mark(m, jnp.asarray(pred))
        recent = runs[:k + 1] if life == 0 else runs[max(0, k + 1 - life):k + 1]
        want = np.any(recent, axis=0) & ~observed
        occ = np.asarray(lm.occupied(m))
        np.testing.assert_array_equal(occ & ~observed, want)
        np.testing.assert_array_equal(np.asarray(m.logodds)[observed], np.asarray(integrate(
            lm.empty_map(CFG, CENTRE), CENTRE, dirs, dist).logodds)[observed])
    assert np.all(np.asarray(m.logodds)[~observed] >= 0) and np.all(np.asarray(m.logodds) <= CFG.clamp[1])


def test_invalid_rays_change_nothing(integrate):
    """Rays marked not valid (lost returns) leave the map as if they had not been cast."""
    dirs, dist = _scan()
    valid = np.arange(dirs.shape[0]) % 3 != 0
    m0 = lm.empty_map(CFG, CENTRE)
    some = jax.jit(lambda m, o, d, r, v: lm.integrate(CFG, m, o, d, r, None, v))(m0, CENTRE, dirs, dist,
                                                                                   jnp.asarray(valid))
    only = integrate(m0, CENTRE, dirs[valid], dist[valid])
    np.testing.assert_array_equal(np.asarray(some.logodds), np.asarray(only.logodds))
    np.testing.assert_array_equal(np.asarray(some.observed), np.asarray(only.observed))
    assert int(some.observed.sum()) < int(integrate(m0, CENTRE, dirs, dist).observed.sum())


def test_bad_prediction_life_is_named():
    with pytest.raises(ValueError, match="MapConfig.prediction_life"):
        lm.MapConfig(prediction_life=-1)


def test_prediction_columns_and_vmap():
    cols = dataclasses.replace(CFG, fill_columns=True)
    m = lm.empty_map(cols, CENTRE)
    pred = jnp.zeros(cols.shape, bool).at[5, 6, 3].set(True)
    marked = lm.mark_predicted(cols, m, pred)
    assert bool(jnp.all(marked.logodds[5, 6] > 0)) and int(lm.occupied(marked).sum()) == cols.shape[2]
    centres = jnp.stack([CENTRE, CENTRE + 1.0])
    batch = jax.vmap(lambda c: lm.empty_map(CFG, c))(centres)
    assert batch.logodds.shape == (2,) + CFG.shape
    np.testing.assert_allclose(batch.origin[1] - batch.origin[0], 1.0, atol=1e-5)


def test_lidar_cloud_in_a_room_marks_its_walls(integrate):
    from omega_jax.geometry import raycast
    from scenes import box_room

    lidar = raycast.Lidar(n_azimuth=90, n_elevation=3, elevation_deg=(-5.0, 5.0), max_range=CFG.max_range, cull_k=None)
    yaw = 0.4
    rot = jnp.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]], jnp.float32)
    cloud = raycast.scan(lidar, box_room(1.25, 3.0), CENTRE, rot)  # walls mid-voxel, off the voxel boundaries
    m = lm.integrate_cloud(CFG, lm.empty_map(CFG, CENTRE), CENTRE, rot, lidar.offset, lidar.directions(), cloud.dist)
    # Every return, taken to the world frame, lands in an occupied voxel on a wall; the robot's own voxel is free.
    world = np.asarray(CENTRE) + np.asarray(cloud.points) @ np.asarray(rot).T
    assert np.all(np.asarray(cloud.hit))
    assert np.all(np.asarray(lm.query(CFG, m, jnp.asarray(world))))
    assert np.allclose(np.abs(world[:, :2]).max(axis=1), 1.25, atol=1e-4)
    flat, _ = lm.voxel_index(CFG, m, CENTRE)
    assert float(m.logodds.ravel()[flat]) < 0
