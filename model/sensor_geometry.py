"""Sensor geometry: the bending angle from each sensor (eq 3.5-3.8) and its forward models.

Pure functions, used by the sensor services, the simulator and the offline evaluation alike.
"""

from __future__ import annotations

import math

from model import pcc_generated as gen

Vec3 = tuple[float, float, float]


def accel_tilt_rad(accel_mps2: Vec3) -> float:
    """Tilt of one IMU about its x axis from its specific force, eq 3.5/3.6: atan2(-a_y, a_z)."""
    return math.atan2(-accel_mps2[1], accel_mps2[2])


def accel_angle_rad(accel_base_mps2: Vec3, accel_tip_mps2: Vec3) -> float:
    """theta_accel = theta_x,tip - theta_x,base, eq 3.7, wrapped to (-pi, pi]."""
    diff = accel_tilt_rad(accel_tip_mps2) - accel_tilt_rad(accel_base_mps2)
    return math.atan2(math.sin(diff), math.cos(diff))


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
