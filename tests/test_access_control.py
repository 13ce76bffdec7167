"""Zenoh access control: only lqg's puts on valves/command reach the valves; an operator may
estop; the laptop may only subscribe; a session without credentials is not let in."""

from __future__ import annotations

import ipaddress
import os
import stat
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from conftest import _spawn, _stop, wait_until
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


class _Statuses:
    """Every ValveStatus of a subscription (``on_sample``), the newest by ``latest()``."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.seen: list[ValveStatus] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        m = decode(str(sample.key_expr), sample.payload.to_bytes())
        with self.lock:
            self.seen.append(m)

    def latest(self) -> ValveStatus | None:
        with self.lock:
            return self.seen[-1] if self.seen else None


def _command_for(pub, seconds: float, psi: float) -> None:  # noqa: ANN001
    """Put a valve command of ``psi`` on chamber 3 at 100 Hz for ``seconds``."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        t = time.time_ns()
        pub.put(encode(PressureCommand(t_ns=t, pressure_pa=(0.0, 0.0, psi * PSI_TO_PA),
                                       t_source_ns=t)))
        time.sleep(0.01)


@pytest.mark.parametrize("mode", ["usrpwd", "tls"])
def test_only_the_authorised_identities_reach_the_valves(mode, tmp_path):
    """Over user-password identities, and over mutual TLS with certificate common names."""
    from conftest import free_port

    port = free_port()
    endpoint = f"{'tcp' if mode == 'usrpwd' else 'tls'}/127.0.0.1:{port}"
    secrets_dir = tmp_path / "acl"
    write_acl(secrets_dir)
    if mode == "tls":
        pytest.importorskip("cryptography")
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

    statuses = _Statuses()
    on_status, latest, command_for = statuses.on_sample, statuses.latest, _command_for

    try:
        assert wait_for_tcp(f"tcp/127.0.0.1:{port}", 10.0, threading.Event())
        # the valve service with the simulated host's devices (what `softfuse sim` runs)
        valves = subprocess.Popen(
            [sys.executable, "-m", "sim.emulated_host", "valves", "--robot", ROBOT, "--mode",
             "client", "--connect", endpoint, *_flags(mode, "valves", secrets_dir)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"))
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
            # nor on a key expression that includes valves/command: no rule names it, and the
            # valves refuse a sample of a wildcard key
            command_for(fusion.declare_publisher("softfuse/**/valves/command"), 1.0, 20.0)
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


def test_certificates_chain_to_the_ca_and_carry_the_names_given(tmp_path):
    """Read back from the files: every leaf signed by the CA's key, CN = the identity, its key
    the one of its certificate; the router's names and addresses; the keys mode 0600."""
    x509 = pytest.importorskip("cryptography.x509")
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.hazmat.primitives.serialization import load_pem_private_key
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    def load(d, name: str):  # noqa: ANN001, ANN202
        return x509.load_pem_x509_certificate((d / f"{name}.pem").read_bytes())

    def signed_by(cert, ca) -> bool:  # noqa: ANN001
        try:
            ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes,
                                   ec.ECDSA(cert.signature_hash_algorithm))
        except InvalidSignature:
            return False
        return True

    written = write_certificates(tmp_path / "a", ("localhost", "robot.local"),
                                 ("127.0.0.1", "10.1.2.3"), identities=("lqg", "laptop"))
    write_certificates(tmp_path / "b", identities=("lqg",))  # another CA
    d = tmp_path / "a"
    assert {p.name for p in written} == {"access_control_tls.json5", "ca.pem", "router.pem",
                                         "router.key", "lqg.pem", "lqg.key", "laptop.pem",
                                         "laptop.key"}
    ca = load(d, "ca")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert ca.extensions.get_extension_for_class(x509.KeyUsage).value.key_cert_sign
    assert signed_by(ca, ca)
    public_keys = [ca.public_key()]
    for name in ("router", "lqg", "laptop"):
        cert = load(d, name)
        assert signed_by(cert, ca)
        assert not signed_by(cert, load(tmp_path / "b", "ca"))
        assert cert.issuer == ca.subject
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        assert cert.extensions.get_extension_for_class(x509.KeyUsage).value.digital_signature
        assert set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == {
            ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        key = load_pem_private_key((d / f"{name}.key").read_bytes(), password=None)
        assert isinstance(key.curve, ec.SECP256R1)
        assert key.public_key() == cert.public_key()
        public_keys.append(cert.public_key())
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        if name == "router":
            assert sans.get_values_for_type(x509.DNSName) == ["localhost", "robot.local"]
            assert sans.get_values_for_type(x509.IPAddress) == [
                ipaddress.ip_address("127.0.0.1"), ipaddress.ip_address("10.1.2.3")]
        else:
            assert sans.get_values_for_type(x509.DNSName) == [name]
            assert sans.get_values_for_type(x509.IPAddress) == []
    assert len({k.public_numbers() for k in public_keys}) == 4  # a key of its own each
    for name in ("ca", "router", "lqg", "laptop"):
        assert stat.S_IMODE(os.stat(d / f"{name}.key").st_mode) == 0o600, name


def test_only_chain_lqg_commands_an_arms_segment_and_only_operators_stop_it(tmp_path):
    """An arm's segment valves (``valves`` with segment = 1, keys segment/1/valves/*): the
    planar controller, the fusion and the laptop cannot command them, a service cannot stop
    them; chain_lqg arms them and an operator's segment estop stops them (user-password)."""
    from conftest import free_port

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    secrets_dir = tmp_path / "acl"
    write_acl(secrets_dir)
    router = _spawn("router", "--listen", endpoint,
                    "--credentials", str(secrets_dir / "credentials.txt"),
                    "--access-control", str(secrets_dir / "access_control.json5"))
    procs = [router]
    statuses = _Statuses()
    on_status, latest, command_for = statuses.on_sample, statuses.latest, _command_for

    def session(name: str) -> zenoh.Session:
        return open_session(ZenohSettings(mode="client", connect=[endpoint],
                                          **_identity("usrpwd", name, secrets_dir)))

    try:
        assert wait_for_tcp(endpoint, 10.0, threading.Event())
        valves = subprocess.Popen(
            [sys.executable, "-m", "sim.emulated_host", "valves", "--robot", ROBOT, "--mode",
             "client", "--connect", endpoint, "--set", "segment=1",
             *_flags("usrpwd", "valves", secrets_dir)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"))
        procs.append(valves)
        command_key = keys.full_key(ROBOT, keys.segment_valves(1, "command"))
        estop_key = keys.full_key(ROBOT, keys.segment_valves(1, "estop"))
        with session("laptop") as laptop, session("fusion") as fusion, \
                session("lqg") as lqg, session("chain_lqg") as chain_lqg, \
                session("operator") as operator:
            sub = laptop.declare_subscriber(
                keys.full_key(ROBOT, keys.segment_valves(1, "status")), on_status)
            assert wait_until(lambda: latest() is not None, 15.0)
            for intruder in (laptop, fusion, lqg):   # lqg commands the planar robot only
                command_for(intruder.declare_publisher(command_key), 1.0, 20.0)
                assert latest().state == ValveState.VENTED, intruder
                assert latest().output_pa == (0.0, 0.0, 0.0)
            # nor on a key expression that includes the segment's (no rule names it: the
            # valves refuse a sample of a wildcard key)
            for wild in ("softfuse/**/segment/1/valves/command",
                         f"softfuse/{ROBOT}/segment/*/valves/command"):
                command_for(fusion.declare_publisher(wild), 1.0, 20.0)
                assert latest().state == ValveState.VENTED, wild
                assert latest().output_pa == (0.0, 0.0, 0.0)
            fusion.declare_publisher(estop_key).put(encode(EStop(
                t_ns=time.time_ns(), action=EStopAction.ENGAGE, operator="mallory",
                reason="test")))
            command_for(chain_lqg.declare_publisher(command_key), 2.5, 10.0)
            assert latest().state == ValveState.ARMED
            assert latest().output_pa[2] == pytest.approx(10 * PSI_TO_PA, rel=1e-3)
            operator.declare_publisher(estop_key).put(encode(EStop(
                t_ns=time.time_ns(), action=EStopAction.ENGAGE, operator="alice",
                reason="test")))
            assert wait_until(lambda: latest().state == ValveState.ESTOP, 3.0)
            sub.undeclare()
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                _stop(p)
