"""Zenoh access control: only lqg's puts on valves/command reach the valves; an operator may
estop; the laptop may only subscribe; a session without credentials is not let in."""

from __future__ import annotations

import shutil
import threading
import time

import pytest
import zenoh
from test_integration_processes import _spawn, _stop

from conftest import wait_until
from model.parameters import PSI_TO_PA
from orchestration.acl import write_acl, write_certificates
from orchestration.supervisor import wait_for_tcp
from schemas import (
    EStop,
    EStopAction,
    PressureCommand,
    ValveState,
    ValveStatus,
    decode,
    encode,
    keys,
)
from services.runtime.config import ZenohSettings
from services.runtime.session import open_session, zenoh_config

ROBOT = "acltest"


def _identity(mode: str, name: str, d) -> dict:  # noqa: ANN001
    if mode == "usrpwd":
        return {"user": name, "password_file": str(d / f"{name}.password")}
    return {"tls_ca": str(d / "ca.pem"), "tls_certificate": str(d / f"{name}.pem"),
            "tls_private_key": str(d / f"{name}.key")}


def _flags(mode: str, name: str, d) -> list[str]:  # noqa: ANN001
    i = _identity(mode, name, d)
    if mode == "usrpwd":
        return ["--user", i["user"], "--password-file", i["password_file"]]
    return ["--tls", i["tls_ca"], i["tls_certificate"], i["tls_private_key"]]


@pytest.mark.parametrize("mode", ["usrpwd", "tls"])
def test_only_the_authorised_identities_reach_the_valves(mode, tmp_path):
    """Over user-password identities, and over mutual TLS with certificate common names."""
    from conftest import free_port

    port = free_port()
    endpoint = f"{'tcp' if mode == 'usrpwd' else 'tls'}/127.0.0.1:{port}"
    secrets_dir = tmp_path / "acl"
    write_acl(secrets_dir)
    if mode == "tls":
        if shutil.which("openssl") is None:
            pytest.skip("the openssl command is not installed")
        write_certificates(secrets_dir)
        router = _spawn("router", "--listen", endpoint, *_flags(mode, "router", secrets_dir),
                        "--access-control", str(secrets_dir / "access_control_tls.json5"))
    else:
        router = _spawn("router", "--listen", endpoint,
                        "--credentials", str(secrets_dir / "credentials.txt"),
                        "--access-control", str(secrets_dir / "access_control.json5"))
    procs = [router]

    def _session(name: str) -> zenoh.Session:
        return open_session(ZenohSettings(mode="client", connect=[endpoint],
                                          **_identity(mode, name, secrets_dir)))

    statuses: list[ValveStatus] = []
    lock = threading.Lock()

    def on_status(sample: zenoh.Sample) -> None:
        m = decode(str(sample.key_expr), sample.payload.to_bytes())
        with lock:
            statuses.append(m)

    def latest() -> ValveStatus | None:
        with lock:
            return statuses[-1] if statuses else None

    def command_for(pub, seconds: float, psi: float) -> None:  # noqa: ANN001
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            t = time.time_ns()
            pub.put(encode(PressureCommand(t_ns=t, pressure_pa=(0.0, 0.0, psi * PSI_TO_PA),
                                           t_source_ns=t)))
            time.sleep(0.01)

    try:
        assert wait_for_tcp(f"tcp/127.0.0.1:{port}", 10.0, threading.Event())
        valves = _spawn("run", "valves", "--robot", ROBOT, "--mode", "client", "--connect",
                        endpoint, *_flags(mode, "valves", secrets_dir))
        procs.append(valves)
        command_key = keys.full_key(ROBOT, keys.VALVES_COMMAND)
        with _session("laptop") as laptop, _session("fusion") as fusion, \
                _session("lqg") as lqg, _session("operator") as operator:
            sub = laptop.declare_subscriber(keys.full_key(ROBOT, keys.VALVES_STATUS), on_status)
            assert wait_until(lambda: latest() is not None, 15.0)  # the laptop may subscribe
            # neither the laptop nor another service may command the valves
            for intruder in (laptop, fusion):
                command_for(intruder.declare_publisher(command_key), 1.0, 20.0)
                assert latest().state == ValveState.VENTED
                assert latest().output_pa == (0.0, 0.0, 0.0)
            # nor stop them: only operators put on valves/estop
            estop = EStop(t_ns=time.time_ns(), action=EStopAction.ENGAGE, operator="mallory",
                          reason="test")
            fusion.declare_publisher(keys.full_key(ROBOT, keys.VALVES_ESTOP)).put(encode(estop))
            # the controller may
            command_for(lqg.declare_publisher(command_key), 2.5, 10.0)  # past a 1 Hz status
            assert latest().state == ValveState.ARMED
            assert latest().output_pa[2] == pytest.approx(10 * PSI_TO_PA, rel=1e-3)
            # and an operator's estop does stop them
            operator.declare_publisher(keys.full_key(ROBOT, keys.VALVES_ESTOP)).put(
                encode(EStop(t_ns=time.time_ns(), action=EStopAction.ENGAGE,
                             operator="alice", reason="test")))
            assert wait_until(lambda: latest().state == ValveState.ESTOP, 3.0)
            sub.undeclare()
        # a session without credentials (or without a certificate of this CA) is not let in
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh_config(ZenohSettings(mode="client", connect=[endpoint])))
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                _stop(p)
