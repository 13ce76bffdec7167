"""Sensor geometry: the bending angle from each sensor (eq 3.5-3.8) and its forward models.

Pure functions, used by the sensor services, the simulator and the offline evaluation alike.
"""

from __future__ import annotations

import math

from model import pcc_generated as gen

Vec3 = tuple[float, float, float]


def _dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


class Mount:
    """How an IMU sits on the joint, in the IMU's own axes.

    Parameters
    ----------
    axis : (3,) tuple
        Unit vector of the bending axis: a positive bend is a right-handed rotation about it.
    up : (3,) tuple
        Unit vector perpendicular to ``axis`` that points up (along gravity's reaction) when
        the joint is straight.

    The thesis's eq 3.5-3.6, atan2(-a_y, a_z), is ``Mount(axis=(-1, 0, 0), up=(0, 0, 1))``:
    a positive bend turns the IMU about -x. Its gyro then reads the bending rate as -omega_x.
    """

    __slots__ = ("axis", "up", "side")

    def __init__(self, axis: Vec3 = (-1.0, 0.0, 0.0), up: Vec3 = (0.0, 0.0, 1.0)) -> None:
        if abs(_dot(axis, axis) - 1.0) > 1e-6 or abs(_dot(up, up) - 1.0) > 1e-6:
            raise ValueError(f"axis {axis} and up {up} must be unit vectors")
        if abs(_dot(axis, up)) > 1e-6:
            raise ValueError(f"up {up} must be perpendicular to axis {axis}")
        self.axis = axis
        self.up = up
        self.side = _cross(axis, up)  # completes (axis, up, side) to a right-handed frame

    def tilt_rad(self, accel_mps2: Vec3) -> float:
        """Rotation about the bending axis from the specific force (eq 3.5/3.6 generalised).

        The reaction to gravity, seen from an IMU turned by theta about ``axis``, turns by
        -theta in the (up, side) plane: theta = -atan2(a . side, a . up).
        """
        return -math.atan2(_dot(accel_mps2, self.side), _dot(accel_mps2, self.up))

    def rate_rps(self, gyro_rps: Vec3) -> float:
        """Angular rate about the bending axis."""
        return _dot(gyro_rps, self.axis)


THESIS_MOUNT = Mount()
STANDARD_GRAVITY_MPS2 = 9.80665


def accel_excess_mps2(norm_base_mps2: float, norm_tip_mps2: float) -> float:
    """How far either IMU's |a| is from g [m/s^2]: 0 when both feel gravity alone, large when
    one is accelerating (its accelerometer angle is then off)."""
    return max(abs(norm_base_mps2 - STANDARD_GRAVITY_MPS2),
               abs(norm_tip_mps2 - STANDARD_GRAVITY_MPS2))


def wrap_rad(angle: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return math.atan2(math.sin(angle), math.cos(angle))


def accel_tilt_rad(accel_mps2: Vec3) -> float:
    """Tilt of one IMU about its x axis from its specific force, eq 3.5/3.6: atan2(-a_y, a_z)."""
    return math.atan2(-accel_mps2[1], accel_mps2[2])


def accel_angle_rad(
    accel_base_mps2: Vec3,
    accel_tip_mps2: Vec3,
    base: Mount = THESIS_MOUNT,
    tip: Mount = THESIS_MOUNT,
) -> float:
    """theta_accel = theta_tip - theta_base, eq 3.7, wrapped to (-pi, pi]."""
    return wrap_rad(tip.tilt_rad(accel_tip_mps2) - base.tilt_rad(accel_base_mps2))


def gyro_relative_rate_rps(
    gyro_base_rps: Vec3,
    gyro_tip_rps: Vec3,
    base: Mount = THESIS_MOUNT,
    tip: Mount = THESIS_MOUNT,
) -> float:
    """Bending rate from the two gyroscopes: tip minus base about the bending axis."""
    return tip.rate_rps(gyro_tip_rps) - base.rate_rps(gyro_base_rps)


def wire_angle_rad(l1_m: float, l2_m: float, radial_distance_m: float) -> float:
    """theta_wire = (L1 - L2) / (2 d_r), eq 3.8 (constant curvature)."""
    return (l1_m - l2_m) / (2.0 * radial_distance_m)


def wire_lengths_m(q_rad: float, length_m: float, radial_distance_m: float) -> tuple[float, float]:
    """Forward model of eq 3.8: wire 1 on the outside of a positive bend, wire 2 inside.

    A fibre at distance d_r from the neutral axis of an arc of length L and angle q has length
    L +- d_r q.
    """
    return length_m + radial_distance_m * q_rad, length_m - radial_distance_m * q_rad


def tip_position_m(q_rad: float, length_m: float) -> tuple[float, float]:
    """Tip (end of the arc) in the base frame's bending plane, x and y [m] (robot along -y)."""
    return length_m * gen.tip_x_shape(q_rad), length_m * gen.tip_y_shape(q_rad)


def tip_acceleration_mps2(
    q_rad: float, qd_rps: float, qdd_rps2: float, length_m: float
) -> tuple[float, float]:
    """Linear acceleration of the tip in the base frame [m/s^2]: p'(q) q_ddot + p''(q) q_dot^2."""
    qd2 = qd_rps * qd_rps
    ax = length_m * (gen.tip_x_shape_dq(q_rad) * qdd_rps2 + gen.tip_x_shape_dq2(q_rad) * qd2)
    ay = length_m * (gen.tip_y_shape_dq(q_rad) * qdd_rps2 + gen.tip_y_shape_dq2(q_rad) * qd2)
    return ax, ay
