"""Reference trajectories and the low-level controllers of the air-ground robot.

The planner hands over a uniform cubic B-spline plus a ground/air mode per segment; :func:`reference_at` evaluates
it in closed form with the geometry's basis (``omega_jax.geometry.bspline``). In the air an SE(3) geometric
controller (Lee, Leok, McClamroch 2010) tracks position, velocity, acceleration and yaw; on the ground the thrust is
tilted along the heading just enough to push the robot forward while the passive wheels carry its weight and resist
sideways motion. Both force laws are always computed and the mode selects one (cheap, and branch-free under vmap).
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.geometry.bspline import locate_segment, segment_coefficients, segment_derivatives
from omega_jax.sim.robot import GRAVITY, RobotConfig, body_heading

__all__ = [
    "ControlConfig",
    "Reference",
    "Spline",
    "body_heading",
    "desired_force",
    "ground_heading",
    "mix",
    "mixer_matrix",
    "quat_to_rot",
    "reference_at",
    "rotor_thrusts",
    "spline_through",
]

_E3 = jnp.array([0.0, 0.0, 1.0])


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    """Gains (SI units) of the air and ground controllers."""

    kp: float = 6.0
    kv: float = 4.0
    kr: float = 2.0
    kw: float = 0.25
    kw_yaw: float = 0.4  # yaw-rate damping, above kw: at kw a ground turn overshoots and the robot leaves its path
    ground_kp: float = 4.0
    ground_kv: float = 3.0
    max_tilt: float = 0.5  # rad: the ground thrust leans at most this far from vertical
    min_lift: float = 0.3  # fraction of the weight kept as thrust on the ground (attitude authority)
    max_lift: float = 0.8  # fraction of the weight the ground thrust may lift: the wheels stay loaded
    heading_gain: float = 1.5  # 1/s: lateral position error that turns the desired heading
    heading_speed: float = 0.05  # m/s: below this the robot keeps its current yaw
    max_yaw_error: float = 0.6  # rad: the yaw commanded to the attitude loop is at most this far from the current one
    align_angle: float = 1.0  # rad: on the ground, a push that speeds the robot up fades to 0 at this heading error
    reverse: bool = True  # on the ground, a way behind is driven in reverse (off: the robot turns to face it, as a forward sensor needs)


@flax.struct.dataclass
class Reference:
    """Commanded state at one instant: pos, vel, acc (3,) world frame (m, m/s, m/s^2), yaw () rad, ground () bool."""

    pos: jax.Array
    vel: jax.Array
    acc: jax.Array
    yaw: jax.Array
    ground: jax.Array


@flax.struct.dataclass
class Spline:
    """Uniform cubic B-spline: ctrl (N, 3) control points (m), knot interval dt () s, ground (N - 3,) bool mode of
    each segment. Defined for t in [0, (N - 3) dt]; clamped outside."""

    ctrl: jax.Array
    dt: jax.Array
    ground: jax.Array

    @property
    def duration(self) -> jax.Array:
        return (self.ctrl.shape[-2] - 3) * self.dt


def reference_at(spline: Spline, t: jax.Array) -> Reference:
    """The reference at time t (s): position, velocity, acceleration, yaw along the velocity, segment mode."""
    n_seg = spline.ctrl.shape[0] - 3
    seg, u = locate_segment(jnp.clip(t / spline.dt, 0.0, n_seg), n_seg)
    coef = segment_coefficients(jax.lax.dynamic_slice_in_dim(spline.ctrl, seg, 4, axis=0))
    moving = (t >= 0) & (t <= spline.duration)  # clamped ends hold still
    pos, vel, acc = segment_derivatives(coef, u, spline.dt)
    vel = jnp.where(moving, vel, 0.0)
    acc = jnp.where(moving, acc, 0.0)
    return Reference(pos, vel, acc, jnp.arctan2(vel[1], vel[0]), spline.ground[seg])


def spline_through(points: np.ndarray, dt: float, ground: np.ndarray) -> Spline:
    """A B-spline that starts and ends at rest at the first/last of ``points`` (K, 3): the interior control points
    are the given points, the ends are tripled. ``ground`` (K + 1,) is the mode of each segment."""
    ctrl = np.concatenate([points[:1], points[:1], points, points[-1:], points[-1:]])
    ground = np.asarray(ground, bool)
    if ground.shape != (len(ctrl) - 3,):
        raise ValueError(f"need one mode per segment: {len(ctrl) - 3}, got {ground.shape}")
    return Spline(jnp.asarray(ctrl, jnp.float32), jnp.asarray(dt, jnp.float32), jnp.asarray(ground))


def _wrap(angle):
    """Angle (rad) wrapped into [-pi, pi)."""
    return jnp.mod(angle + np.pi, 2 * np.pi) - np.pi


def _vee(m):
    return jnp.array([m[2, 1], m[0, 2], m[1, 0]])


def quat_to_rot(q: jax.Array) -> jax.Array:
    """(3, 3) rotation of a unit MuJoCo quaternion (w, x, y, z)."""
    w, x, y, z = q
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _desired_rot(b3, yaw):
    b1c = jnp.array([jnp.cos(yaw), jnp.sin(yaw), 0.0])
    b2 = jnp.cross(b3, b1c)
    b2 = b2 / jnp.maximum(jnp.linalg.norm(b2), 1e-6)
    return jnp.stack([jnp.cross(b2, b3), b2, b3], axis=1)


def ground_heading(cfg: ControlConfig, ref: Reference, pos: jax.Array, heading: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The ground controller's desired yaw () rad for a robot at ``pos`` (3,) m heading along ``heading`` (3,)
    (unit, horizontal) and how far its push is let through, align () in [0, 1]: 1 facing the desired yaw,
    fading (cosine) to 0 at a heading error of ``align_angle``. The heading follows the reference velocity turned toward the lateral
    position error, forwards or backwards whichever is nearer (with ``cfg.reverse``; off: always forwards); below
    ``heading_speed`` the robot keeps its yaw. The wheels roll only along the heading: pushing while the heading
    is far from the way to go drives the robot sideways off its path, so it turns first."""
    current = jnp.arctan2(heading[1], heading[0])
    steer = (ref.vel - cfg.heading_gain * (pos - ref.pos))[:2]
    fast = jnp.linalg.norm(steer) > cfg.heading_speed
    along = jnp.arctan2(steer[1], steer[0])
    behind = (jnp.abs(_wrap(along - current)) > np.pi / 2) & cfg.reverse
    along = jnp.where(behind, along + np.pi, along)
    yaw = jnp.where(fast, along, current)
    off = np.cos(cfg.align_angle)
    return yaw, jnp.clip((jnp.cos(yaw - current) - off) / (1.0 - off), 0.0, 1.0)


def desired_force(
    cfg: ControlConfig, robot: RobotConfig, ref: Reference, pos: jax.Array, vel: jax.Array, heading: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """World-frame thrust vector (3,) N and desired yaw () rad for the reference's mode; ``heading`` (3,) is the
    unit horizontal direction the wheels roll along (body x projected).

    Air: F = -kp e_p - kv e_v + m a_d + m g e3. Ground: the horizontal part of the tracking force along the desired
    heading, plus just enough lift to lean the thrust by it (at most ``max_tilt``, at least ``min_lift`` of the
    weight, at most ``max_lift`` of it, so the robot never leaves the ground in ground mode); the heading follows
    the reference velocity, turned toward the lateral position error, forwards or backwards, whichever is nearer
    the current heading: the wheels roll both ways, so a target behind is reached by reversing, not by a U-turn
    (with ``cfg.reverse`` off the heading always faces the way to go: a forward camera sees where the robot drives).
    A push that would speed the robot up fades (cosine) to zero as the heading error reaches ``align_angle``, and
    the lift rises toward ``max_lift`` meanwhile for the rotors' yaw torque: the robot turns before it drives.
    Below ``heading_speed`` (a hold, a hover) the robot keeps its yaw.
    """
    m = robot.mass
    e_p, e_v = pos - ref.pos, vel - ref.vel
    f_air = -cfg.kp * e_p - cfg.kv * e_v + m * ref.acc + m * GRAVITY * _E3
    current = jnp.arctan2(heading[1], heading[0])
    yaw_ground, align = ground_heading(cfg, ref, pos, heading)
    yaw_air = jnp.where(jnp.linalg.norm(ref.vel[:2]) > cfg.heading_speed, ref.yaw, current)
    max_push = cfg.max_lift * m * GRAVITY * np.tan(cfg.max_tilt)
    push = jnp.clip((-cfg.ground_kp * e_p - cfg.ground_kv * e_v + m * ref.acc) @ heading, -max_push, max_push)
    push = jnp.where(push * (vel @ heading) >= 0, push * align, push)
    # Yaw torque comes from the rotors' drag, so it grows with their thrust: a turn gets up to max_lift of it.
    turn_lift = cfg.min_lift + (cfg.max_lift - cfg.min_lift) * (1.0 - align)
    lift = jnp.maximum(jnp.abs(push) / np.tan(cfg.max_tilt), turn_lift * m * GRAVITY)
    f_ground = push * heading + lift * _E3
    return jnp.where(ref.ground, f_ground, f_air), jnp.where(ref.ground, yaw_ground, yaw_air)


def mixer_matrix(robot: RobotConfig) -> np.ndarray:
    """(4, 4) map from rotor thrusts (N) to the body wrench [thrust N, roll, pitch, yaw torque N m]."""
    r = robot.rotor_positions()
    return np.stack([np.ones(4), r[:, 1], -r[:, 0], robot.rotor_spin() * robot.yaw_coeff])


def rotor_thrusts(
    cfg: ControlConfig, robot: RobotConfig, ref: Reference, pos, rot, vel, omega_body
) -> jax.Array:
    """(4,) rotor thrusts (N, within [0, thrust_max]) tracking ``ref`` from the state pos (3,), rot (3, 3),
    vel (3,) world frame and omega_body (3,) body frame."""
    heading = body_heading(rot)
    force, yaw = desired_force(cfg, robot, ref, pos, vel, heading)
    # The geometric controller's attitude error fades to zero, tilt and yaw parts both, as the yaw error nears pi
    # (the robot then neither turns nor leans): the yaw is approached at most max_yaw_error at a time.
    current = jnp.arctan2(heading[1], heading[0])
    yaw = current + jnp.clip(_wrap(yaw - current), -cfg.max_yaw_error, cfg.max_yaw_error)
    b3 = force / jnp.maximum(jnp.linalg.norm(force), 1e-6)
    rot_d = _desired_rot(b3, yaw)
    e_r = 0.5 * _vee(rot_d.T @ rot - rot.T @ rot_d)
    inertia = jnp.asarray(robot.inertia)
    damping = jnp.array([cfg.kw, cfg.kw, cfg.kw_yaw])
    torque = -cfg.kr * e_r - damping * omega_body + jnp.cross(omega_body, inertia * omega_body)
    return mix(robot, jnp.concatenate([(force @ rot[:, 2])[None], torque]))


def mix(robot: RobotConfig, wrench: jax.Array) -> jax.Array:
    """(4,) rotor thrusts (N) for a body wrench (4,) [thrust, roll, pitch, yaw torque], yaw de-prioritised.

    Thrust, roll and pitch are allocated first; the yaw part is scaled down until no rotor leaves
    [0, thrust_max], because clipping a saturated yaw demand would steal roll/pitch authority and tip the robot.
    """
    inv = jnp.asarray(np.linalg.inv(mixer_matrix(robot)), jnp.float32)
    base = inv[:, :3] @ wrench[:3]
    yaw = inv[:, 3] * wrench[3]
    room = jnp.where(yaw > 0, robot.thrust_max - base, base)
    scale = jnp.clip(jnp.min(jnp.where(jnp.abs(yaw) > 1e-9, jnp.maximum(room, 0.0) / jnp.maximum(jnp.abs(yaw), 1e-9), 1.0)), 0.0, 1.0)
    return jnp.clip(base + scale * yaw, 0.0, robot.thrust_max)
