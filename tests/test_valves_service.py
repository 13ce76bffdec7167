"""The valve service as a process on the simulated robot's devices (``python -m
sim.emulated_host valves``): commands pass clamped, silence and EStop vent, SIGTERM vents; every
write to the DAC is published on valves/applied, and is what the emulated DAC then outputs."""

from __future__ import annotations

import threading
import time

import zenoh

from conftest import Received, _spawn, _spawn_emulated, _stop, reap, wait_matching, wait_until
from model.parameters import PSI_TO_PA
from orchestration.supervisor import wait_for_tcp
from schemas import (
    EStop,
    EStopAction,
    PressureCommand,
    SchemaError,
    ValveState,
    ValveStatus,
    decode,
    encode,
    keys,
)
from services.runtime.config import ZenohSettings
from services.runtime.session import open_session

ROBOT = "valvetest"


def test_valves_clamp_vent_on_silence_estop_and_sigterm(endpoint):
    router = _spawn("router", "--listen", endpoint)
    procs = [router]
    try:
        assert wait_for_tcp(endpoint, 10.0, threading.Event())
        # the default buses are "emulated": only the emulated host has them
        valves = _spawn_emulated("valves", "--robot", ROBOT, "--mode", "client", "--connect",
                                 endpoint)
        procs.append(valves)
        statuses: list[ValveStatus] = []
        applied: list[PressureCommand] = []  # valves/applied: what the service wrote
        regulators: list[PressureCommand] = []  # sim/regulators: what the emulated DAC output
        lock = threading.Lock()
        applied_key = keys.full_key(ROBOT, keys.VALVES_APPLIED)
        regulators_key = keys.full_key(ROBOT, keys.SIM_REGULATORS)

        def on_status(sample: zenoh.Sample) -> None:
            try:
                m = decode(str(sample.key_expr), sample.payload.to_bytes())
            except SchemaError as exc:
                raise AssertionError(str(exc)) from exc
            with lock:
                if str(sample.key_expr) == applied_key:
                    applied.append(m)
                elif str(sample.key_expr) == regulators_key:
                    regulators.append(m)
                else:
                    statuses.append(m)

        def latest() -> ValveStatus | None:
            with lock:
                return statuses[-1] if statuses else None

        with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session:
            subs = [session.declare_subscriber(key, on_status) for key in
                    (keys.full_key(ROBOT, keys.VALVES_STATUS), applied_key, regulators_key)]
            cmd = session.declare_publisher(keys.full_key(ROBOT, keys.VALVES_COMMAND))
            estop = session.declare_publisher(keys.full_key(ROBOT, keys.VALVES_ESTOP))
            assert wait_until(lambda: latest() is not None, 10.0)
            assert wait_matching(cmd) and wait_matching(estop)  # the valves' subscriptions
            assert latest().state == ValveState.VENTED
            p_max = latest().p_max_pa
            assert p_max == 35 * PSI_TO_PA
            sources: set[int] = set()  # the t_source_ns of every command sent

            def command_until(pressure, done, timeout_s=3.0) -> bool:
                """Command at 100 Hz until ``done()`` (status comes on changes and at 1 Hz)."""
                deadline = time.monotonic() + timeout_s
                while time.monotonic() < deadline:
                    source = time.time_ns()
                    sources.add(source)
                    cmd.put(encode(PressureCommand(t_ns=time.time_ns(), pressure_pa=pressure,
                                                   t_source_ns=source)))
                    if done():
                        return True
                    time.sleep(0.01)
                return False

            # asking for far too much on p3 and a negative pressure on p1
            sent_at_ns = time.time_ns()
            assert command_until((-5e4, 0.0, 9e6), lambda: latest().output_pa[2] > 0)
            s = latest()
            assert s.state == ValveState.ARMED
            assert s.output_pa[0] == 0.0 and 0.0 < s.output_pa[2] <= p_max
            # silence: vented within the 100 ms watchdog (+ a loop period + transport)
            silence_started = time.monotonic()
            armed_until_ns = time.time_ns()
            assert wait_until(lambda: latest().state == ValveState.VENTED, 2.0)
            vent_after = time.monotonic() - silence_started
            assert latest().output_pa == (0.0, 0.0, 0.0)
            assert "watchdog" in latest().reason
            assert vent_after < 0.1 + 0.01 + 0.1
            # what reached the DAC is the clamped output, never the command, and the
            # emulated DAC's outputs are those set points to within one 12-bit step
            assert wait_until(lambda: any(a.pressure_pa[2] > 0 for a in applied), 2.0)
            with lock:
                written = [a for a in applied if sent_at_ns <= a.t_ns <= armed_until_ns]
                output = list(regulators)
            assert written and all(a.pressure_pa[0] == 0.0 and a.pressure_pa[1] == 0.0
                                   and 0.0 <= a.pressure_pa[2] <= p_max for a in written)
            # each write names the newest sample behind it: that of a command it follows
            assert all(a.t_source_ns in sources for a in written if a.pressure_pa[2] > 0)
            lsb_pa = 0.5e6 / 4095  # the ITV1030's full scale over the MCP4728's codes
            newest = max(written, key=lambda a: a.t_ns).pressure_pa
            assert any(all(abs(r - w) <= lsb_pa for r, w in zip(o.pressure_pa, newest,
                                                                strict=True))
                       for o in output), (newest, output[-3:])
            # the simulator's regulators name no sensor sample: no latency is read from them
            assert output and all(o.t_source_ns == 0 for o in output)
            # estop holds against further commands until an explicit re-arm
            estop.put(encode(EStop(t_ns=time.time_ns(), action=EStopAction.ENGAGE,
                                   operator="alice", reason="test")))
            assert wait_until(lambda: latest().state == ValveState.ESTOP, 2.0)
            for _ in range(30):
                cmd.put(encode(PressureCommand(t_ns=time.time_ns(), pressure_pa=(1e5, 1e5, 1e5),
                                               t_source_ns=0)))
                time.sleep(0.01)
            assert latest().state == ValveState.ESTOP and latest().output_pa == (0.0, 0.0, 0.0)
            estop.put(encode(EStop(t_ns=time.time_ns(), action=EStopAction.REARM,
                                   operator="alice")))
            assert wait_until(lambda: latest().state == ValveState.VENTED, 2.0)
            assert command_until((0.0, 0.0, 1e5), lambda: latest().output_pa[2] > 0)
            assert latest().state == ValveState.ARMED
            # SIGTERM while armed: the last status says vented, outputs zero
            assert _stop(valves) < 1.0
            assert wait_until(lambda: latest().reason == "shutdown", 2.0)
            assert latest().output_pa == (0.0, 0.0, 0.0)
            with lock:  # and the last write to the DAC vented it
                assert applied[-1].pressure_pa == (0.0, 0.0, 0.0)
                assert regulators[-1].pressure_pa == (0.0, 0.0, 0.0)
            print(f"\nwatchdog vent {vent_after * 1e3:.0f} ms after the last command")
            for entity in (*subs, cmd, estop):
                entity.undeclare()
    finally:
        reap(procs)


def test_a_segments_valves_keep_to_its_keys_and_obey_the_robots_estop(endpoint):
    """An arm's segment 2 (``segment = 2``): commands on segment/2/valves/command only, its
    status and writes on segment/2/valves/..., vented on silence; the operator's robot-wide
    valves/estop stops it as its own segment/2/valves/estop does."""
    router = _spawn("router", "--listen", endpoint)
    procs = [router]
    try:
        assert wait_for_tcp(endpoint, 10.0, threading.Event())
        valves = _spawn_emulated("valves", "--robot", ROBOT, "--mode", "client", "--connect",
                                 endpoint, "--set", "segment=2")
        procs.append(valves)
        statuses, applied = Received(), Received()

        def latest() -> ValveStatus | None:
            got = statuses.all()
            return got[-1] if got else None

        def full(relative: str) -> str:
            return keys.full_key(ROBOT, relative)

        with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session:
            subs = [session.declare_subscriber(full(keys.segment_valves(2, "status")),
                                               statuses.on_sample),
                    session.declare_subscriber(full(keys.segment_valves(2, "applied")),
                                               applied.on_sample),
                    # the planar keys stay silent: nothing of segment 2 goes there
                    session.declare_subscriber(full(keys.VALVES_STATUS), statuses.on_sample)]
            mine = session.declare_publisher(full(keys.segment_valves(2, "command")))
            others = [session.declare_publisher(full(keys.segment_valves(1, "command"))),
                      session.declare_publisher(full(keys.VALVES_COMMAND))]
            robot_estop = session.declare_publisher(full(keys.VALVES_ESTOP))
            own_estop = session.declare_publisher(full(keys.segment_valves(2, "estop")))
            other_estop = session.declare_publisher(full(keys.segment_valves(1, "estop")))
            assert wait_until(lambda: latest() is not None, 10.0)
            assert wait_matching(mine) and wait_matching(robot_estop)
            assert wait_matching(own_estop)

            def command(pub, seconds: float, pressure=(0.0, 0.0, 1e5)) -> None:
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    pub.put(encode(PressureCommand(t_ns=time.time_ns(), pressure_pa=pressure,
                                                   t_source_ns=time.time_ns())))
                    time.sleep(0.01)

            for other in others:  # another segment's commands, or the planar robot's
                command(other, 0.5)
                assert latest().state == ValveState.VENTED
                assert all(a.pressure_pa == (0.0, 0.0, 0.0) for a in applied.all())
            command(mine, 0.5)
            assert latest().state == ValveState.ARMED and latest().output_pa[2] > 0
            assert any(a.pressure_pa[2] > 0 for a in applied.all())
            assert wait_until(lambda: latest().state == ValveState.VENTED, 2.0)  # silence
            assert "watchdog" in latest().reason
            # another segment's e-stop is not this one's; the robot's is
            other_estop.put(encode(EStop(t_ns=time.time_ns(), action=EStopAction.ENGAGE,
                                         operator="bob", reason="segment 1")))
            command(mine, 0.3)
            assert latest().state == ValveState.ARMED
            robot_estop.put(encode(EStop(t_ns=time.time_ns(), action=EStopAction.ENGAGE,
                                         operator="alice", reason="the whole arm")))
            assert wait_until(lambda: latest().state == ValveState.ESTOP, 2.0)
            command(mine, 0.3)
            assert latest().state == ValveState.ESTOP and latest().output_pa == (0.0, 0.0, 0.0)
            own_estop.put(encode(EStop(t_ns=time.time_ns(), action=EStopAction.REARM,
                                       operator="alice")))
            assert wait_until(lambda: latest().state == ValveState.VENTED, 2.0)
            assert _stop(valves) < 1.0
            assert all(s.state in (ValveState.VENTED, ValveState.ARMED, ValveState.ESTOP)
                       for s in statuses.all())
            for entity in (*subs, mine, *others, robot_estop, own_estop, other_estop):
                entity.undeclare()
    finally:
        reap(procs)
