"""The paper's worlds: MJCF of one shared model, random per-world layouts, mover trajectories, obstacle scene.

``static``: 80 walls + 20 rings; ``dynamic``: 80 moving obstacles + 20 stationary rings, both 20 x 20 x 5 m
(OMEGA's simulation setup); ``toy``: a small world for tests. All worlds of a kind share one ``MjModel``; a
:class:`Layout` (sampled from a key) sets wall geoms (``geom_pos/geom_quat``) and ring bodies
(``body_pos/body_quat``) through :func:`apply_layout`, and movers are mocap bodies on analytic bouncing
straight-line trajectories (:func:`mover_state`), so their velocities are known to planners.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from omega_jax.geometry.primitives import KINDS, Prims, Scene
from omega_jax.sim.robot import RobotConfig, robot_xml

__all__ = ["CLASS_NAMES", "FLOOR", "WALL", "RING", "MOVER", "REMISSION", "WorldConfig", "world_config", "Layout",
           "WorldTables", "world_xml", "world_tables", "sample_layout", "mover_state", "apply_layout",
           "layout_into_mujoco", "scene_from_poses"]

# Semantic classes of scene primitives (and of ray hits); 0 = no hit.
CLASS_NAMES = ("none", "floor", "wall", "ring", "mover")
FLOOR, WALL, RING, MOVER = 1, 2, 3, 4
# Simulated LiDAR remission (reflectivity in [0, 1]) of each surface class (not measured: a fixed value per class).
REMISSION = {0: 0.0, FLOOR: 0.3, WALL: 0.5, RING: 0.7, MOVER: 0.6}

_GEOM_KIND = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): "plane",
    int(mujoco.mjtGeom.mjGEOM_BOX): "box",
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
}


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Size and obstacle population of a world kind (m, m/s, rad)."""

    name: str = "static"
    size: tuple[float, float, float] = (20.0, 20.0, 5.0)
    n_walls: int = 80
    n_rings: int = 20
    n_movers: int = 0
    wall_half: tuple[float, float, float] = (1.0, 0.1, 1.0)  # 2 m long, 0.2 m thick, 2 m tall: can be flown over
    ring_radius: float = 0.6
    ring_tube: float = 0.05
    ring_segments: int = 8
    ring_height: tuple[float, float] = (0.7, 1.6)  # ring centre height range
    mover_radius: float = 0.3
    mover_geom: str = "capsule"  # capsule (caps buried in floor/ceiling) or cylinder
    mover_speed: tuple[float, float] = (0.2, 1.0)
    margin: float = 1.0  # start/goal distance from the world's x edges
    keepout: float = 0.8  # extra free radius around start and goal

    @property
    def half_extent(self) -> np.ndarray:
        return np.array(self.size[:2]) / 2


def world_config(name: str) -> WorldConfig:
    """The named world kind: ``static``, ``dynamic`` or ``toy``."""
    if name == "static":
        return WorldConfig()
    if name == "dynamic":
        return WorldConfig(name="dynamic", n_walls=0, n_rings=20, n_movers=80)
    if name == "toy":
        return WorldConfig(
            name="toy", size=(8.0, 8.0, 3.0), n_walls=3, n_rings=2, n_movers=3, mover_geom="cylinder",
            ring_height=(0.7, 1.2), wall_half=(1.0, 0.1, 0.75),
        )
    raise ValueError(f"unknown world {name!r}: expected static, dynamic or toy")


@flax.struct.dataclass
class Layout:
    """Per-world obstacle placement (m, rad, m/s): wall_xy (nw, 2), wall_yaw (nw,), ring_pos (nr, 3),
    ring_yaw (nr,), mover_xy0 (nm, 2), mover_vel (nm, 2), start (3,), goal (3,)."""

    wall_xy: jax.Array
    wall_yaw: jax.Array
    ring_pos: jax.Array
    ring_yaw: jax.Array
    mover_xy0: jax.Array
    mover_vel: jax.Array
    start: jax.Array
    goal: jax.Array


@dataclasses.dataclass(frozen=True)
class WorldTables:
    """Static indices into the compiled model: geoms of each wall/ring/mover, ring bodies, scene geoms by kind,
    semantic class per geom, the robot body."""

    wall_geoms: np.ndarray
    ring_bodies: np.ndarray
    mover_geoms: np.ndarray
    scene_geoms: dict  # kind -> (n,) geom ids
    geom_class: np.ndarray
    robot_body: int


def _yaw_quat(yaw: jax.Array) -> jax.Array:
    """(..., 4) MuJoCo quaternion (w, x, y, z) of a rotation by ``yaw`` about z."""
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], -1)


def _ring_xml(cfg: WorldConfig, i: int) -> str:
    # Ring in the body's y-z plane (axis = local x), built of capsule chords.
    ang = np.linspace(0, 2 * np.pi, cfg.ring_segments + 1)
    pts = cfg.ring_radius * np.stack([np.zeros_like(ang), np.cos(ang), np.sin(ang)], -1)
    geoms = "".join(
        f'<geom name="ring{i}_{j}" type="capsule" size="{cfg.ring_tube}" fromto="{" ".join(map(str, a))} '
        f'{" ".join(map(str, b))}" contype="0" conaffinity="2" rgba="0.9 0.7 0.1 1"/>'
        for j, (a, b) in enumerate(zip(pts[:-1], pts[1:]))
    )
    return f'    <body name="ring{i}" pos="0 0 {cfg.ring_radius}">{geoms}</body>\n'


def world_xml(cfg: WorldConfig, robot: RobotConfig, timestep: float = 0.005) -> str:
    """MJCF of the shared world model: floor, walls, rings, mover mocap bodies, the robot.

    Obstacles have contype 0 / conaffinity 2 and contacts are disabled: MJX creates no contact pair at all
    (collisions are our own signed distance, ``omega_jax.geometry.primitives.clearance``).
    """
    hx, hy = cfg.half_extent
    height = cfg.size[2]
    wx, wy, wz = cfg.wall_half
    walls = "".join(
        f'    <geom name="wall{i}" type="box" size="{wx} {wy} {wz}" pos="0 0 {wz}" contype="0" conaffinity="2"'
        ' rgba="0.6 0.6 0.7 1"/>\n'
        for i in range(cfg.n_walls)
    )
    rings = "".join(_ring_xml(cfg, i) for i in range(cfg.n_rings))
    movers = "".join(
        f'    <body name="mover{i}" mocap="true" pos="0 0 {height / 2}"><geom name="mover{i}" type="{cfg.mover_geom}"'
        f' size="{cfg.mover_radius} {height / 2}" contype="0" conaffinity="2" rgba="0.2 0.6 0.9 1"/></body>\n'
        for i in range(cfg.n_movers)
    )
    body, actuators = robot_xml(robot)
    return f"""<mujoco model="agr_{cfg.name}">
  <option timestep="{timestep}" iterations="1" ls_iterations="4" integrator="Euler">
    <flag contact="disable" eulerdamp="disable"/>
  </option>
  <asset><material name="robot" rgba="0.8 0.3 0.1 1"/></asset>
  <worldbody>
    <light pos="0 0 {height + 2}" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="{hx} {hy} 0.1" contype="0" conaffinity="1" rgba="0.4 0.45 0.4 1"/>
{walls}{rings}{movers}{body}
  </worldbody>
{actuators}
</mujoco>"""


def world_tables(cfg: WorldConfig, m: mujoco.MjModel) -> WorldTables:
    """Index tables of the compiled world model ``m``."""

    def gid(name):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)

    def bid(name):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)

    robot_body = bid("agr")
    geom_class = np.zeros(m.ngeom, np.int32)
    geom_class[gid("floor")] = FLOOR
    geom_class[[gid(f"wall{i}") for i in range(cfg.n_walls)]] = WALL
    ring_bodies = np.array([bid(f"ring{i}") for i in range(cfg.n_rings)], np.int64)
    geom_class[np.isin(m.geom_bodyid, ring_bodies)] = RING
    mover_geoms = np.array([gid(f"mover{i}") for i in range(cfg.n_movers)], np.int64)
    geom_class[mover_geoms] = MOVER
    in_scene = geom_class > 0
    scene_geoms = {
        kind: np.flatnonzero(in_scene & (m.geom_type == t)) for t, kind in _GEOM_KIND.items()
    }
    return WorldTables(
        wall_geoms=np.array([gid(f"wall{i}") for i in range(cfg.n_walls)], np.int64),
        ring_bodies=ring_bodies,
        mover_geoms=mover_geoms,
        scene_geoms=scene_geoms,
        geom_class=geom_class,
        robot_body=robot_body,
    )


def _free_xy(key, n, cfg: WorldConfig, avoid: jax.Array, radius: float, tries: int = 16) -> jax.Array:
    """(n, 2) uniform positions inside the world, each at least ``radius`` from every point of ``avoid`` (k, 2).

    Draws ``tries`` candidates per position and keeps the first acceptable one (rejection sampling with a
    fixed shape); the chance that all candidates are rejected is negligible for the configured worlds.
    """
    half = jnp.asarray(cfg.half_extent)
    cand = jax.random.uniform(key, (n, tries, 2), minval=-half, maxval=half)
    ok = jnp.all(jnp.linalg.norm(cand[:, :, None] - avoid, axis=-1) > radius, axis=-1)
    return cand[jnp.arange(n), jnp.argmax(ok, axis=1)]


def sample_layout(key: jax.Array, cfg: WorldConfig, robot: RobotConfig) -> Layout:
    """A random layout for one world; start and goal lie on opposite x edges and are free of obstacles."""
    ks = jax.random.split(key, 9)
    hx, hy = cfg.half_extent
    ys = jax.random.uniform(ks[0], (2,), minval=-hy + cfg.margin, maxval=hy - cfg.margin)
    start = jnp.array([-hx + cfg.margin, ys[0], robot.wheel_radius])
    goal = jnp.array([hx - cfg.margin, ys[1], robot.wheel_radius])
    ends = jnp.stack([start[:2], goal[:2]])
    free = robot.hull_radius + cfg.keepout
    ring_xy = _free_xy(ks[2], cfg.n_rings, cfg, ends, cfg.ring_radius + free)
    ring_z = jax.random.uniform(ks[3], (cfg.n_rings,), minval=cfg.ring_height[0], maxval=cfg.ring_height[1])
    speed = jax.random.uniform(ks[6], (cfg.n_movers,), minval=cfg.mover_speed[0], maxval=cfg.mover_speed[1])
    heading = jax.random.uniform(ks[7], (cfg.n_movers,), maxval=2 * jnp.pi)
    return Layout(
        wall_xy=_free_xy(ks[1], cfg.n_walls, cfg, ends, np.hypot(*cfg.wall_half[:2]) + free),
        wall_yaw=jax.random.uniform(ks[4], (cfg.n_walls,), maxval=jnp.pi),
        ring_pos=jnp.concatenate([ring_xy, ring_z[:, None]], -1),
        ring_yaw=jax.random.uniform(ks[5], (cfg.n_rings,), minval=-jnp.pi, maxval=jnp.pi),
        mover_xy0=_free_xy(ks[8], cfg.n_movers, cfg, ends, cfg.mover_radius + free),
        mover_vel=speed[:, None] * jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1),
        start=start,
        goal=goal,
    )


def mover_state(cfg: WorldConfig, layout: Layout, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mover centres (nm, 3) m and velocities (nm, 3) m/s at time t (s): straight lines bouncing off the walls."""
    lo = -jnp.asarray(cfg.half_extent) + cfg.mover_radius
    span = 2 * (jnp.asarray(cfg.half_extent) - cfg.mover_radius)
    # Reflection as a triangle wave of the unfolded coordinate s: exact, no state.
    s = jnp.mod(layout.mover_xy0 - lo + layout.mover_vel * t, 2 * span)
    xy = lo + jnp.where(s < span, s, 2 * span - s)
    vel = jnp.where(s < span, layout.mover_vel, -layout.mover_vel)
    n = xy.shape[0]
    z = jnp.full((n, 1), cfg.size[2] / 2)
    return jnp.concatenate([xy, z], -1), jnp.concatenate([vel, jnp.zeros((n, 1))], -1)


def apply_layout(model, tables: WorldTables, cfg: WorldConfig, layout: Layout):
    """The model (``mjx.Model``) with this layout's walls and rings; under ``vmap`` the fields become batched."""
    wz = jnp.full((cfg.n_walls, 1), cfg.wall_half[2])
    return model.tree_replace({
        "geom_pos": model.geom_pos.at[tables.wall_geoms].set(jnp.concatenate([layout.wall_xy, wz], -1)),
        "geom_quat": model.geom_quat.at[tables.wall_geoms].set(_yaw_quat(layout.wall_yaw)),
        "body_pos": model.body_pos.at[tables.ring_bodies].set(layout.ring_pos),
        "body_quat": model.body_quat.at[tables.ring_bodies].set(_yaw_quat(layout.ring_yaw)),
    })


def layout_into_mujoco(
    m: mujoco.MjModel, d: mujoco.MjData, tables: WorldTables, cfg: WorldConfig, layout: Layout, t: float = 0.0
) -> None:
    """Write one world's layout (and movers at time t) into a C ``MjModel``/``MjData`` and run ``mj_forward``.

    For C-side references (``mj_ray``, ``mj_collision``) and debug rendering.
    """
    # The compiler marked the walls "same orientation as their body" (identity quat); C kinematics would then
    # ignore the yaw written below. MJX always uses geom_quat.
    m.geom_sameframe[tables.wall_geoms] = 0
    m.geom_pos[tables.wall_geoms, :2] = np.asarray(layout.wall_xy)
    m.geom_pos[tables.wall_geoms, 2] = cfg.wall_half[2]
    m.geom_quat[tables.wall_geoms] = np.asarray(_yaw_quat(layout.wall_yaw))
    m.body_pos[tables.ring_bodies] = np.asarray(layout.ring_pos)
    m.body_quat[tables.ring_bodies] = np.asarray(_yaw_quat(layout.ring_yaw))
    d.mocap_pos[:] = np.asarray(mover_state(cfg, layout, jnp.asarray(t))[0])
    mujoco.mj_forward(m, d)


def scene_from_poses(tables: WorldTables, geom_xpos, geom_xmat, geom_size) -> Scene:
    """The obstacle :class:`Scene` of one world from its geom poses (ngeom, 3), (ngeom, 3, 3) and sizes (ngeom, 3)."""
    geom_xmat = jnp.reshape(geom_xmat, (-1, 3, 3))
    cls = jnp.asarray(tables.geom_class)

    def group(ids):
        return Prims(geom_xpos[ids], geom_xmat[ids], geom_size[ids], cls[ids], jnp.ones(len(ids), bool))

    return Scene(**{kind: group(tables.scene_geoms[kind]) for kind in KINDS})
