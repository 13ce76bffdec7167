"""``softfuse reference`` and ``softfuse estop``: what an operator asks of the robot.

``reference`` publishes a Reference on control/reference at 50 Hz until Ctrl-C (or
``--duration``): an angle for the closed loop, or chamber pressures for open loop; the lqg
service (``reference = "subscribe"``, its default) follows the newest one. For an arm it
publishes a ChainReference on chain/reference instead, which chain_lqg follows: the tip's
position (``--tip-m X Y Z``, the base frame) or every segment's bend and bending direction
(``--bends-deg B1 D1 B2 D2 ...``, degrees, from the base: (Dx, Dy) = B (cos D, sin D)).
``estop`` engages the valves' emergency stop (or ``--rearm`` leaves it), sent a few times so
that one lost sample does not matter. Both connect as clients (default tcp/127.0.0.1:7447)
and take the same identity flags as the services when the router enforces access control.
"""

from __future__ import annotations

import getpass
import math
import sys
import threading
import time

from model.parameters import PSI_TO_PA
from schemas import (
    MAX_SEGMENTS,
    ChainReference,
    ChainReferenceMode,
    EStop,
    EStopAction,
    Reference,
    ReferenceMode,
    SegmentReference,
    encode,
    keys,
)
from services.runtime.config import ZenohSettings
from services.runtime.session import open_session
from services.runtime.signals import stop_event

RATE_HZ = 50.0


def _settings(connect: list[str], identity: dict[str, str]) -> ZenohSettings:
    return ZenohSettings(mode="client", connect=connect, **identity)


def _reference_message(angle_deg: float | None, pressure_psi: list[float] | None,
                       tip_m: list[float] | None, bends_deg: list[float] | None,
                       seq: int) -> tuple[str, Reference | ChainReference]:
    """The key and the message of one reference (exactly one of the four given)."""
    t_ns = time.time_ns()
    if angle_deg is not None:
        return keys.CONTROL_REFERENCE, Reference(t_ns=t_ns, seq=seq, mode=ReferenceMode.ANGLE,
                                                 theta_ref_rad=math.radians(angle_deg))
    if pressure_psi is not None:
        p = tuple(v * PSI_TO_PA for v in pressure_psi)
        return keys.CONTROL_REFERENCE, Reference(t_ns=t_ns, seq=seq,
                                                 mode=ReferenceMode.PRESSURE,
                                                 pressure_ref_pa=(p[0], p[1], p[2]))
    if tip_m is not None:
        return keys.CHAIN_REFERENCE, ChainReference(
            t_ns=t_ns, seq=seq, mode=ChainReferenceMode.TIP,
            tip_position_m=(tip_m[0], tip_m[1], tip_m[2]))
    pairs = list(zip(bends_deg[::2], bends_deg[1::2], strict=True))  # type: ignore[index]
    return keys.CHAIN_REFERENCE, ChainReference(
        t_ns=t_ns, seq=seq, mode=ChainReferenceMode.BENDS,
        segments=[SegmentReference(bend_x_rad=math.radians(b) * math.cos(math.radians(d)),
                                   bend_y_rad=math.radians(b) * math.sin(math.radians(d)))
                  for b, d in pairs])


def run_reference(connect: list[str], robot: str, angle_deg: float | None,
                  pressure_psi: list[float] | None, duration_s: float | None,
                  identity: dict[str, str], tip_m: list[float] | None = None,
                  bends_deg: list[float] | None = None) -> int:
    given = [v for v in (angle_deg, pressure_psi, tip_m, bends_deg) if v is not None]
    if len(given) != 1:
        print("softfuse reference: give one of --angle-deg, --pressure-psi (a joint), "
              "--tip-m or --bends-deg (an arm)", file=sys.stderr)
        return 2
    values = [angle_deg] if angle_deg is not None else list(given[0])
    if not all(math.isfinite(v) for v in values):
        print("softfuse reference: values must be finite numbers", file=sys.stderr)
        return 2
    if bends_deg is not None and (len(bends_deg) % 2 or len(bends_deg) > 2 * MAX_SEGMENTS):
        print("softfuse reference: --bends-deg takes a bend and a direction [deg] per segment "
              f"(1 to {MAX_SEGMENTS} segments), got {len(bends_deg)} numbers",
              file=sys.stderr)
        return 2
    stop = stop_event()
    session = open_session(_settings(connect, identity), stop)
    if session is None:
        return 130
    started = time.monotonic()
    sent = 0
    key, _ = _reference_message(angle_deg, pressure_psi, tip_m, bends_deg, 0)
    with session:
        pub = session.declare_publisher(keys.full_key(robot, key))
        while not stop.wait(1.0 / RATE_HZ):
            if duration_s is not None and time.monotonic() - started >= duration_s:
                break
            _, ref = _reference_message(angle_deg, pressure_psi, tip_m, bends_deg, sent)
            pub.put(encode(ref))
            sent += 1
        pub.undeclare()
    print(f"softfuse reference: sent {sent} references on {key}")
    return 0


def run_estop(connect: list[str], robot: str, rearm: bool, reason: str,
              identity: dict[str, str]) -> int:
    session = open_session(_settings(connect, identity), threading.Event())
    if session is None:
        return 130
    action = EStopAction.REARM if rearm else EStopAction.ENGAGE
    with session:
        pub = session.declare_publisher(keys.full_key(robot, keys.VALVES_ESTOP))
        time.sleep(0.3)  # let the declaration reach the router before the first sample
        for k in range(3):
            pub.put(encode(EStop(t_ns=time.time_ns(), seq=k, action=action,
                                 operator=getpass.getuser(), reason=reason)))
            time.sleep(0.02)
        time.sleep(0.2)
        pub.undeclare()
    print(f"softfuse estop: {action.value} sent")
    return 0
