"""Videos of simulated trials: frames rendered with ``mujoco.Renderer`` from a recorded trace, written as GIF.

Rendering runs on the host, after the rollouts, from the C model of :mod:`omega_jax.sim.simulator` with one world's layout
written in (:func:`omega_jax.sim.worlds.layout_into_mujoco`); the movers are placed at each frame's time. Headless
machines need ``MUJOCO_GL=egl`` (or ``osmesa``) set before mujoco is first imported (``rollout.py`` sets egl
unless the variable is set).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
from pathlib import Path

import mujoco
import numpy as np

from omega_jax.sim import simulator, worlds

__all__ = ["FLIGHT_RGBA", "GROUND_RGBA", "VideoConfig", "check_renderer", "trial_frames", "write_gif"]

# The path's colours on the ground and in flight, as in the top views of :mod:`omega_jax.evaluation.report`.
GROUND_RGBA = (0.1, 0.6, 0.1, 1.0)
FLIGHT_RGBA = (0.85, 0.1, 0.1, 1.0)
GOAL_RGBA = (1.0, 0.85, 0.0, 0.7)
_GROUND, _FLIGHT, _GOAL = (np.array(c, np.float32) for c in (GROUND_RGBA, FLIGHT_RGBA, GOAL_RGBA))


@dataclasses.dataclass(frozen=True)
class VideoConfig:
    """Frame size (pixels) and the chase camera: ``distance`` (m) behind the robot along the start-goal line,
    ``elevation`` (degrees, negative looks down)."""

    width: int = 320
    height: int = 240
    distance: float = 6.0
    elevation: float = -30.0

    def __post_init__(self):
        if self.width < 16 or self.height < 16:
            raise ValueError(f"video size {self.width} x {self.height}: each side must be at least 16 pixels")


def check_renderer() -> None:
    """Raise ``RuntimeError`` (naming ``MUJOCO_GL``) if ``mujoco.Renderer`` cannot start on this machine."""
    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
    try:
        renderer = mujoco.Renderer(model, 16, 16)
    except Exception as err:  # the GL back ends fail with anything from ImportError to AttributeError
        raise RuntimeError(f"mujoco.Renderer could not start with MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r} "
                           f"({type(err).__name__}: {err}); headless machines need MUJOCO_GL=egl or osmesa") from err
    renderer.close()


def _render_model(s: simulator.Sim, cfg: VideoConfig) -> mujoco.MjModel:
    """A copy of the world model (layouts are written into it) lit for viewing, its offscreen buffer large enough."""
    m = copy.copy(s.mj_model)
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, cfg.width)
    m.vis.global_.offheight = max(m.vis.global_.offheight, cfg.height)
    m.vis.headlight.ambient[:] = 0.35
    m.vis.headlight.diffuse[:] = 0.6
    return m


def _captioned(frame: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw  # the viz extra: imported only where a video is made

    image = Image.fromarray(frame)
    ImageDraw.Draw(image).text((4, 4), text, fill=(255, 255, 255))
    return np.asarray(image)


def _add_geom(scene: mujoco.MjvScene) -> mujoco.MjvGeom | None:
    if scene.ngeom >= scene.maxgeom:
        return None
    scene.ngeom += 1
    return scene.geoms[scene.ngeom - 1]


def _draw_path(scene: mujoco.MjvScene, goal: np.ndarray, pos: np.ndarray, airborne: np.ndarray) -> None:
    """The goal (3,) (a sphere) and the path so far, ``pos`` (T, 3) float64 (capsules coloured by ``airborne``),
    into a scene made by update_scene."""
    eye = np.eye(3).ravel()
    geom = _add_geom(scene)
    if geom is not None:
        mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_SPHERE, np.array([0.25, 0.0, 0.0]), goal, eye, _GOAL)
    for i in range(1, len(pos)):
        geom = _add_geom(scene)
        if geom is None:
            return
        mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), eye,
                            _FLIGHT if airborne[i] else _GROUND)
        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.03, pos[i - 1], pos[i])


def trial_frames(s: simulator.Sim, layout: worlds.Layout, pos: np.ndarray, quat: np.ndarray, airborne: np.ndarray,
                 times: np.ndarray, cfg: VideoConfig = VideoConfig(), captions: list[str] | None = None) -> np.ndarray:
    """Frames of one trial in one world's ``layout`` (no leading axis): robot position ``pos`` (T, 3) m,
    orientation ``quat`` (T, 4) (w, x, y, z) and ``airborne`` (T,) bool at ``times`` (T,) s. Each frame shows the
    goal and the path so far (green on the ground, red in flight), and its caption (top left) if given.
    Returns (T, height, width, 3) uint8."""
    pos, quat = np.asarray(pos, np.float64), np.asarray(quat, np.float64)
    airborne, times = np.asarray(airborne), np.asarray(times)
    n = len(pos)
    if pos.shape[1:] != (3,) or quat.shape != (n, 4) or airborne.shape != (n,) or times.shape != (n,):
        raise ValueError(f"trial_frames: pos {pos.shape}, quat {quat.shape}, airborne {airborne.shape}, times "
                         f"{times.shape}: need (T, 3), (T, 4), (T,), (T,)")
    if captions is not None and len(captions) != n:
        raise ValueError(f"trial_frames: {len(captions)} captions for {n} frames")
    m = _render_model(s, cfg)
    d = mujoco.MjData(m)
    goal = np.asarray(layout.goal, np.float64)
    heading = goal[:2] - np.asarray(layout.start)[:2]
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.azimuth = math.degrees(math.atan2(heading[1], heading[0]))
    camera.elevation = cfg.elevation
    camera.distance = cfg.distance
    frames = np.empty((n, cfg.height, cfg.width, 3), np.uint8)
    renderer = mujoco.Renderer(m, cfg.height, cfg.width)
    try:
        for i in range(n):
            d.qpos[:3], d.qpos[3:7] = pos[i], quat[i]
            worlds.layout_into_mujoco(m, d, s.tables, s.cfg.world, layout, t=float(times[i]))
            camera.lookat[:] = pos[i]
            renderer.update_scene(d, camera)
            _draw_path(renderer.scene, goal, pos[:i + 1], airborne[:i + 1])
            frames[i] = renderer.render() if captions is None else _captioned(renderer.render(), captions[i])
    finally:
        renderer.close()
    return frames


def write_gif(frames: np.ndarray, path: Path, fps: float) -> Path:
    """Write ``frames`` (T, H, W, 3) uint8 as a looping GIF at ``fps`` frames per second; all or nothing."""
    from PIL import Image

    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"write_gif({path}): frames {frames.shape} {frames.dtype}: need (T>0, H, W, 3) uint8")
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    images = [Image.fromarray(f) for f in frames]
    try:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
