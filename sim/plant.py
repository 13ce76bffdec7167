"""The true plant: the PCC joint (model/) driven through an asymmetric pneumatic lag.

Integrated with classic RK4 at a fixed substep (1 ms by default, >= 1 kHz): this is the world
the estimators are judged against, so it uses its own integrator, not the filters' step.
"""

from __future__ import annotations

import math

import msgspec

from model.dynamics import Vec2, Vec3, dynamics
from model.parameters import JointParameters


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

    def advance(self, duration_s: float, command_pa: Vec3) -> None:
        """Hold ``command_pa`` for ``duration_s`` (whole substeps plus one shorter remainder)."""
        self.command_pa = command_pa
        remaining = duration_s
        while remaining > 1e-12:
            h = min(self.substep_s, remaining)
            self._rk4(h)
            remaining -= h

    def _rk4(self, h: float) -> None:
        p = self.joint
        u0 = self.pressure_pa
        u1 = self.lag.advance(u0, self.command_pa, h)
        um = self.lag.advance(u0, self.command_pa, 0.5 * h)
        q, qd = self.x
        f = dynamics
        k1q, k1v = f((q, qd), u0, p)
        k2q, k2v = f((q + 0.5 * h * k1q, qd + 0.5 * h * k1v), um, p)
        k3q, k3v = f((q + 0.5 * h * k2q, qd + 0.5 * h * k2v), um, p)
        k4q, k4v = f((q + h * k3q, qd + h * k3v), u1, p)
        self.x = (
            q + h / 6.0 * (k1q + 2.0 * k2q + 2.0 * k3q + k4q),
            qd + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
        )
        self.pressure_pa = u1
        self.t_s += h
