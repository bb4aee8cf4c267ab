"""The air-ground robot: its MJCF (generated in code) and the analytic spring-damper wheel-ground model.

The robot is one free body (a quadrotor of about 1.5 kg with Skydio-X2-like rotor limits) carrying two passive
wheels whose axle is the body y axis. The wheels are visual only: ground contact is a penalty model evaluated in
JAX and applied through ``xfrc_applied``, because any MJX contact row switches on the constraint solver, which
costs most of the throughput (docs/deviations.md).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

__all__ = ["LIDAR_OFFSET", "GRAVITY", "RobotConfig", "body_heading", "robot_xml", "wheel_wrench"]

# Where the LiDAR sits on the robot (body frame, m): on its centre, 0.25 m above the floor.
LIDAR_OFFSET = (0.0, 0.0, 0.15)
GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """Physical parameters of the air-ground robot (SI units)."""

    mass: float = 1.5
    inertia: tuple[float, float, float] = (0.015, 0.015, 0.027)
    arm: float = 0.12  # rotor sites at (+-arm, +-arm, rotor_height) in the body frame
    rotor_height: float = 0.05
    thrust_max: float = 8.0  # N per rotor: thrust/weight ~2.2
    yaw_coeff: float = 0.0201  # reaction torque per newton of thrust (Skydio X2)
    hull_radius: float = 0.25  # sphere used for obstacle collision
    wheel_radius: float = 0.1
    wheel_track: float = 0.15  # wheel centres at (0, +-wheel_track, 0) in the body frame
    wheel_stiffness: float = 4000.0  # N/m: ~2 mm sink under the robot's weight
    wheel_damping: float = 120.0  # N s/m
    lateral_damping: float = 60.0  # N s/m of sideways slip, capped by Coulomb friction
    friction: float = 0.8
    rolling_resistance: float = 0.03
    rolling_eps: float = 0.05  # m/s: smooths the sign of rolling resistance near standstill

    def rotor_positions(self) -> np.ndarray:
        """(4, 3) rotor sites in the body frame, ordered front-left, back-left, back-right, front-right."""
        a, h = self.arm, self.rotor_height
        return np.array([[a, a, h], [-a, a, h], [-a, -a, h], [a, -a, h]])

    def rotor_spin(self) -> np.ndarray:
        """(4,) yaw-torque signs of the rotors (alternating, so equal thrusts give no yaw torque)."""
        return np.array([1.0, -1.0, 1.0, -1.0])

    def wheel_offsets(self) -> np.ndarray:
        """(2, 3) wheel centres in the body frame."""
        return np.array([[0.0, self.wheel_track, 0.0], [0.0, -self.wheel_track, 0.0]])


def robot_xml(cfg: RobotConfig, name: str = "agr") -> tuple[str, str]:
    """MJCF of the robot: ``(body_xml, actuator_xml)``, a ``<body>`` for ``<worldbody>`` and its ``<actuator>`` block.

    The hull sphere has contype 0 so MJX never pairs it with
    obstacles (collisions are our own signed distance); rgba alpha 0 hides it from rays.
    """
    ixx, iyy, izz = cfg.inertia
    sites = "\n".join(
        f'      <site name="rotor{i}" pos="{x} {y} {z}" size="0.0635 0.005" type="cylinder" rgba="0.2 0.2 0.2 1"/>'
        for i, (x, y, z) in enumerate(cfg.rotor_positions())
    )
    wheels = "\n".join(
        f'      <geom name="wheel{i}" type="cylinder" pos="{x} {y} {z}" euler="1.5708 0 0" size="{cfg.wheel_radius} 0.015"'
        ' contype="0" conaffinity="0" group="2" rgba="0.1 0.1 0.1 1"/>'
        for i, (x, y, z) in enumerate(cfg.wheel_offsets())
    )
    body = f"""
    <body name="{name}" pos="0 0 {cfg.wheel_radius}">
      <freejoint name="{name}_root"/>
      <inertial pos="0 0 0" mass="{cfg.mass}" diaginertia="{ixx} {iyy} {izz}"/>
      <geom name="{name}_hull" type="sphere" size="{cfg.hull_radius}" contype="0" conaffinity="0" rgba="0 0 0 0"/>
      <geom name="{name}_frame" type="box" size="{cfg.arm} 0.03 0.02" contype="0" conaffinity="0" group="2"
            rgba="0.8 0.3 0.1 1" material="robot"/>
{wheels}
{sites}
    </body>"""
    motors = "\n".join(
        f'    <motor name="thrust{i}" site="rotor{i}" gear="0 0 1 0 0 {s * cfg.yaw_coeff}" ctrllimited="true"'
        f' ctrlrange="0 {cfg.thrust_max}"/>'
        for i, s in enumerate(cfg.rotor_spin())
    )
    return body, f"  <actuator>\n{motors}\n  </actuator>"


def body_heading(rot: jnp.ndarray) -> jnp.ndarray:
    """(3,) the unit horizontal direction the wheels roll along: body x of ``rot`` (3, 3) projected."""
    heading = jnp.array([rot[0, 0], rot[1, 0], 0.0])
    return heading / jnp.maximum(jnp.linalg.norm(heading), 1e-6)


def _wheel_contact_points(cfg: RobotConfig, pos: jnp.ndarray, rot: jnp.ndarray) -> jnp.ndarray:
    """(2, 3) world-frame lowest points of the two wheel discs."""
    centres = pos + jnp.asarray(cfg.wheel_offsets()) @ rot.T
    axle = rot[:, 1]
    # Lowest point of a disc: project -z onto the wheel plane (normal = axle).
    down = jnp.array([0.0, 0.0, -1.0]) + axle[2] * axle
    down = down / jnp.maximum(jnp.linalg.norm(down), 1e-6)
    return centres + cfg.wheel_radius * down


def wheel_wrench(
    cfg: RobotConfig, pos: jnp.ndarray, rot: jnp.ndarray, vel: jnp.ndarray, omega_body: jnp.ndarray
) -> jnp.ndarray:
    """Ground wrench of the passive wheels as ``xfrc_applied`` for the robot body.

    Args:
      pos: (3,) centre of mass, world frame (m); rot: (3, 3) body-to-world rotation; vel: (3,) world-frame
        linear velocity (m/s); omega_body: (3,) body-frame angular velocity (rad/s).
    Returns:
      (6,) world-frame [force (N), torque about the centre of mass (N m)].

    Per wheel: normal spring-damper N = max(0, k pen - c v_z) while penetrating; sideways slip is resisted up to
    the friction cone (non-holonomic rolling); rolling resistance along the heading.
    """
    contact = _wheel_contact_points(cfg, pos, rot)
    arm = contact - pos
    omega = rot @ omega_body
    v_contact = vel + jnp.cross(omega, arm)
    pen = -contact[:, 2]
    normal = jnp.where(pen > 0, jnp.maximum(cfg.wheel_stiffness * pen - cfg.wheel_damping * v_contact[:, 2], 0.0), 0.0)
    fwd = body_heading(rot)
    lat = jnp.array([-fwd[1], fwd[0], 0.0])
    v_fwd = v_contact @ fwd
    v_lat = v_contact @ lat
    cap = cfg.friction * normal
    f_lat = -jnp.clip(cfg.lateral_damping * v_lat, -cap, cap)
    f_roll = -cfg.rolling_resistance * normal * jnp.tanh(v_fwd / cfg.rolling_eps)
    forces = normal[:, None] * jnp.array([0.0, 0.0, 1.0]) + f_lat[:, None] * lat + f_roll[:, None] * fwd
    torque = jnp.sum(jnp.cross(arm, forces), axis=0)
    return jnp.concatenate([jnp.sum(forces, axis=0), torque])
