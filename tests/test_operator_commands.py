"""``softfuse reference`` and ``softfuse estop`` against the lqg and valve services (the valves
on the simulated robot's devices: ``python -m sim.emulated_host valves``)."""

from __future__ import annotations

import threading

import pytest
import zenoh

from conftest import HealthWatch, _spawn, _spawn_emulated, _stop, wait_until
from model.parameters import PSI_TO_PA
from orchestration.supervisor import wait_for_tcp
from schemas import ValveState, ValveStatus, decode, keys
from services.runtime.config import ZenohSettings
from services.runtime.session import open_session

ROBOT = "optest"


def test_an_operator_drives_the_valves_through_lqg_and_stops_them(endpoint):
    router = _spawn("router", "--listen", endpoint)
    procs = [router]
    statuses: list[ValveStatus] = []
    lock = threading.Lock()

    def on_status(sample: zenoh.Sample) -> None:
        with lock:
            statuses.append(decode(str(sample.key_expr), sample.payload.to_bytes()))

    def latest() -> ValveStatus | None:
        with lock:
            return statuses[-1] if statuses else None

    try:
        assert wait_for_tcp(endpoint, 10.0, threading.Event())
        common = ["--robot", ROBOT, "--connect", endpoint]
        procs.append(_spawn_emulated("valves", *common, "--mode", "client"))
        procs.append(_spawn("run", "lqg", *common, "--mode", "client"))  # reference: subscribe
        commands: list[bytes] = []
        watch = HealthWatch()
        with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session:
            sub = session.declare_subscriber(keys.full_key(ROBOT, keys.VALVES_STATUS), on_status)
            cmd = session.declare_subscriber(keys.full_key(ROBOT, keys.VALVES_COMMAND),
                                             lambda s: commands.append(s.payload.to_bytes()))
            health = session.declare_subscriber(keys.full_key(ROBOT, keys.health("lqg")),
                                                watch.on_sample)
            assert wait_until(lambda: latest() is not None, 15.0)
            # nothing moves until an operator asks: lqg is up and connected (its Health
            # reaches us through the router) and holds, saying why ...
            assert wait_until(lambda: (h := watch.get("lqg")) is not None
                              and "no control/reference yet" in h.last_error, 15.0), (
                watch.get("lqg"))
            with lock:
                heard = len(statuses)
            # ... and a status that arrives after that still says vented: nothing commanded
            assert wait_until(lambda: len(statuses) > heard, 3.0)
            assert latest().state == ValveState.VENTED
            assert not commands
            ref = _spawn("reference", *common, "--pressure-psi", "0", "0", "12",
                         "--duration", "10")
            procs.append(ref)
            assert wait_until(lambda: latest().state == ValveState.ARMED
                              and latest().output_pa[2] == pytest.approx(12 * PSI_TO_PA), 10.0)
            estop = _spawn("estop", *common, "--reason", "test")
            assert estop.wait(timeout=20) == 0
            assert wait_until(lambda: latest().state == ValveState.ESTOP, 3.0)
            assert latest().output_pa == (0.0, 0.0, 0.0)
            rearm = _spawn("estop", *common, "--rearm")
            assert rearm.wait(timeout=20) == 0
            # re-armed, and the operator's reference (still running) arms the valves again
            assert wait_until(lambda: latest().state == ValveState.ARMED, 5.0)
            assert ref.wait(timeout=20) == 0
            assert "sent" in ref.stdout.read()
            for entity in (sub, cmd, health):
                entity.undeclare()
        bad = _spawn("reference", *common, "--angle-deg", "10", "--pressure-psi", "1", "1", "1")
        out, _ = bad.communicate(timeout=20)
        assert bad.returncode == 2 and "give one of --angle-deg, --pressure-psi" in out
        assert "Traceback" not in out
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                _stop(p)
