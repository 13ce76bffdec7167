"""The true plant: the PCC joint (model/) driven through an asymmetric pneumatic lag.

Integrated with classic RK4 at a fixed substep (1 ms by default, >= 1 kHz): this is the world
the estimators are judged against, so it uses its own integrator, not the filters' step.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import msgspec

from model.dynamics import BENDING_ROW, Vec2, Vec3, dynamics
from model.parameters import JointParameters
from model.pcc_generated import dynamics_terms


class PneumaticLag(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """First-order chamber response to the regulator set point, slower when deflating.

    Attributes
    ----------
    inflate_tau_s : float
        Time constant while the set point is above the chamber pressure.
    deflate_tau_s : float
        Time constant while it is below (no vacuum: deflation is slow).
    """

    inflate_tau_s: float = 0.08
    deflate_tau_s: float = 0.35

    def __post_init__(self) -> None:
        for name in ("inflate_tau_s", "deflate_tau_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")

    def advance(self, pressure_pa: Vec3, command_pa: Vec3, dt_s: float) -> Vec3:
        """Exact first-order step of each chamber toward its set point over dt_s."""
        up = math.exp(-dt_s / self.inflate_tau_s)
        down = math.exp(-dt_s / self.deflate_tau_s)
        p1, p2, p3 = pressure_pa
        c1, c2, c3 = command_pa
        return (
            c1 + (p1 - c1) * (up if c1 > p1 else down),
            c2 + (p2 - c2) * (up if c2 > p2 else down),
            c3 + (p3 - c3) * (up if c3 > p3 else down),
        )


class Plant:
    """The simulated joint's true state, advanced in fixed substeps.

    Parameters
    ----------
    joint : JointParameters
        The true parameters (nominal scaled by the scenario's ``truth``).
    lag : PneumaticLag
        Chamber dynamics.
    substep_s : float
        RK4 step, at most 1 ms for a >= 1 kHz integration.
    """

    def __init__(
        self, joint: JointParameters, lag: PneumaticLag, substep_s: float = 1e-3
    ) -> None:
        if not 0.0 < substep_s <= 1e-3:
            raise ValueError(f"substep_s must be in (0, 0.001], got {substep_s!r}")
        self.joint = joint
        self.lag = lag
        self.substep_s = substep_s
        self.x: Vec2 = (0.0, 0.0)
        self.pressure_pa: Vec3 = (0.0, 0.0, 0.0)
        self.command_pa: Vec3 = (0.0, 0.0, 0.0)
        self.t_s = 0.0

    @property
    def qdd_rps2(self) -> float:
        """True angular acceleration now (eq 3.9 at the current state and chamber pressures)."""
        return dynamics(self.x, self.pressure_pa, self.joint)[1]

    def advance(self, duration_s: float, command_pa: Vec3 | Callable[[float], Vec3]) -> None:
        """Advance ``duration_s`` (whole substeps plus one shorter remainder).

        ``command_pa`` is the regulator set point, held, or a function of time evaluated at the
        start of every substep (a waveform sampled at the integration rate).

        Classic RK4 on eq 3.9 with the chamber pressures advanced exactly (first-order lag)
        within each substep; written out in one loop because it runs 1000 times a second.
        """
        schedule = command_pa if callable(command_pa) else None
        if schedule is None:
            self.command_pa = command_pa
        remaining = duration_s
        if remaining <= 1e-12:
            return
        p = self.joint
        ml2 = p.mass_kg * p.length_m * p.length_m
        mgl = p.mass_kg * p.gravity_mps2 * p.length_m
        k, d, izz4 = p.stiffness_nm_per_rad, p.damping_nms_per_rad, 0.25 * p.izz_kgm2
        alpha = p.alpha_nm_per_pa
        r1, r2, r3 = BENDING_ROW
        c1, c2, c3 = self.command_pa if schedule is None else schedule(self.t_s)
        inflate, deflate = self.lag.inflate_tau_s, self.lag.deflate_tau_s
        terms = dynamics_terms
        q, qd = self.x
        p1, p2, p3 = self.pressure_pa
        t_s = self.t_s
        cached_h = -1.0
        up_h = down_h = 0.0
        while remaining > 1e-12:
            h = self.substep_s if remaining > self.substep_s else remaining
            remaining -= h
            if schedule is not None:
                c1, c2, c3 = schedule(t_s)
            # chambers: exact first-order step toward the set point, at h/2 and h
            if h != cached_h:
                cached_h = h
                up_h, down_h = math.exp(-0.5 * h / inflate), math.exp(-0.5 * h / deflate)
            f1 = up_h if c1 > p1 else down_h
            f2 = up_h if c2 > p2 else down_h
            f3 = up_h if c3 > p3 else down_h
            m1, m2, m3 = c1 + (p1 - c1) * f1, c2 + (p2 - c2) * f2, c3 + (p3 - c3) * f3
            n1 = c1 + (p1 - c1) * f1 * f1
            n2 = c2 + (p2 - c2) * f2 * f2
            n3 = c3 + (p3 - c3) * f3 * f3
            tau0 = alpha * (r1 * p1 + r2 * p2 + r3 * p3)  # eq 3.2-3.3
            taum = alpha * (r1 * m1 + r2 * m2 + r3 * m3)
            tau1 = alpha * (r1 * n1 + r2 * n2 + r3 * n3)
            # eq 3.9 at the four RK4 stages: q'' = (tau - M' q'^2 / 2 - G - K q - D q') / M
            s_m, s_mq, s_g = terms(q)
            a1 = (tau0 - 0.5 * ml2 * s_mq * qd * qd - mgl * s_g - k * q - d * qd) / (
                izz4 + ml2 * s_m)
            q2, v2 = q + 0.5 * h * qd, qd + 0.5 * h * a1
            s_m, s_mq, s_g = terms(q2)
            a2 = (taum - 0.5 * ml2 * s_mq * v2 * v2 - mgl * s_g - k * q2 - d * v2) / (
                izz4 + ml2 * s_m)
            q3, v3 = q + 0.5 * h * v2, qd + 0.5 * h * a2
            s_m, s_mq, s_g = terms(q3)
            a3 = (taum - 0.5 * ml2 * s_mq * v3 * v3 - mgl * s_g - k * q3 - d * v3) / (
                izz4 + ml2 * s_m)
            q4, v4 = q + h * v3, qd + h * a3
            s_m, s_mq, s_g = terms(q4)
            a4 = (tau1 - 0.5 * ml2 * s_mq * v4 * v4 - mgl * s_g - k * q4 - d * v4) / (
                izz4 + ml2 * s_m)
            q, qd = (q + h / 6.0 * (qd + 2.0 * v2 + 2.0 * v3 + v4),
                     qd + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4))
            p1, p2, p3 = n1, n2, n3
            t_s += h
        self.x = (q, qd)
        self.pressure_pa = (p1, p2, p3)
        self.command_pa = (c1, c2, c3)
        self.t_s = t_s
