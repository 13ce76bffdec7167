"""Shared fixtures and helpers: free loopback ports, Zenoh settings for tests (scouting always
off), service processes (``_spawn``, ``_spawn_emulated``, ``_stop``), Health watching, waiting
for routes (``wait_routed``) and the soak tests' trial counts (``soak_trials``)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import zenoh

from model.chain_parameters import ChainParameters, SegmentParameters
from schemas import Health, SchemaError, decode
from services.runtime.config import ZenohSettings


def varied_chain(n: int, gravity_mps2: tuple[float, float, float] | None = None,
                 **overrides: Any) -> ChainParameters:
    """N segments of differing size, with axial inertia and rest bends, so that no term hides
    behind a symmetry (the chain model's and the chain simulator's tests)."""
    segments = tuple(
        SegmentParameters(**{
            "length_m": 0.17 - 0.03 * j, "mass_kg": 0.35 - 0.08 * j,
            "bending_inertia_kgm2": 0.01 / (j + 1), "axial_inertia_kgm2": 0.004 / (j + 1),
            "stiffness_nm_per_rad": 2.0 - 0.4 * j, "damping_nms_per_rad": 0.3,
            "rest_bend_rad": (0.02 * j, -0.01 * j), **overrides})
        for j in range(n))
    if gravity_mps2 is None:
        return ChainParameters(segments=segments)
    return ChainParameters(segments=segments, gravity_mps2=gravity_mps2)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def endpoint() -> str:
    """A fresh tcp/127.0.0.1 endpoint nobody listens on yet."""
    return f"tcp/127.0.0.1:{free_port()}"


def peer(listen: list[str] | None = None, connect: list[str] | None = None) -> ZenohSettings:
    return ZenohSettings(
        mode="peer", listen=listen or [], connect=connect or [], multicast_scouting=False
    )


def wait_until(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Poll ``predicate`` every 10 ms until it holds or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture(scope="session")
def seed7_scenarios(tmp_path_factory):
    """The benchmark with seed 7 (a realisation no tuning saw) and 30 s runs."""
    from sim.scenario import default_scenarios_path, load_scenarios

    text = default_scenarios_path().read_text().replace("seed = 1", "seed = 7")
    path = tmp_path_factory.mktemp("sc") / "seed7_30s.toml"
    path.write_text(text.replace("duration_s = 60.0", "duration_s = 30.0"))
    return load_scenarios(path)


class FakeTime:
    """A clock that moves only when someone sleeps or a test sets ``now``."""

    def __init__(self) -> None:
        self.now = 0.0

    def clock(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += s


def start_sim(*args: str) -> subprocess.Popen:
    """``softfuse sim ARGS`` in a session of its own, stdout and stderr piped (text)."""
    return subprocess.Popen([sys.executable, "-m", "orchestration.cli", "sim", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def kill_sim(sim: subprocess.Popen) -> None:
    """Kill a ``start_sim`` that is still running, with every service it started: killing the
    supervisor alone would leave its children running (and loading the machine)."""
    if sim.poll() is None:
        os.killpg(sim.pid, signal.SIGKILL)
        sim.wait(timeout=10)



# ---- service processes -----------------------------------------------------------------------

def _spawn(*args: str) -> subprocess.Popen:
    """``softfuse ARGS`` (``python -m orchestration.cli``), stdout and stderr merged (text)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "orchestration.cli", *args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )


def _spawn_emulated(name: str, *args: str, emulate: dict[str, Any] | None = None
                    ) -> subprocess.Popen:
    """Service ``name`` on the simulated robot's devices: ``python -m sim.emulated_host NAME
    [--emulate KEY=VALUE ...] ARGS`` (the flags of ``softfuse run NAME``), as ``softfuse sim``
    starts it; the only way a service's ``"emulated"`` buses exist."""
    from schemas.config_files import assignments

    flags = [item for text in assignments(emulate or {}) for item in ("--emulate", text)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "sim.emulated_host", name, *flags, *args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )


def _stop(proc: subprocess.Popen) -> float:
    """SIGTERM, wait (at most 5 s); the seconds it took to exit."""
    started = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=5)
    return time.monotonic() - started


def reap(procs: list[subprocess.Popen]) -> None:
    """Kill and wait for every process of ``procs`` still running (a test's ``finally``)."""
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)


class HealthWatch:
    """The newest Health of every service, from a subscriber on ``health/*``."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latest: dict[str, Health] = {}

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            message = decode(str(sample.key_expr), sample.payload.to_bytes())
        except SchemaError as exc:  # the test must see it: a Health that does not decode
            raise AssertionError(f"undecodable Health: {exc}") from exc
        with self.lock:
            self.latest[message.service] = message

    def get(self, service: str) -> Health | None:
        with self.lock:
            return self.latest.get(service)


class Received:
    """Every message of a subscription, decoded, in arrival order (``on_sample`` is the
    callback); bytes that do not decode fail the test (a service under test sent them)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.messages: list = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            m = decode(str(sample.key_expr), sample.payload.to_bytes())
        except SchemaError as exc:
            raise AssertionError(str(exc)) from exc
        with self.lock:
            self.messages.append(m)

    def all(self) -> list:
        with self.lock:
            return list(self.messages)


def _logger(endpoint: str, *args: str, robot: str) -> subprocess.Popen:
    """``softfuse log --connect ENDPOINT --robot ROBOT ARGS``, stdout and stderr piped."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "orchestration.cli", "log", "--connect", endpoint,
         "--robot", robot, *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _wait_ready(proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    """Until a ``_logger`` says it is subscribed (its ``softfuse log:`` line)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if "softfuse log:" in line:
            return
        if proc.poll() is not None:
            break
    raise AssertionError(f"softfuse log did not start: {proc.stderr.read()}")


# ---- routes ----------------------------------------------------------------------------------

def wait_matching(publisher: zenoh.Publisher, timeout_s: float = 10.0) -> bool:
    """Until ``publisher`` knows of a subscriber on its key (its matching status): a new
    publisher's first puts go nowhere until the route is known."""
    return wait_until(lambda: publisher.matching_status.matching, timeout_s)


def wait_routed(session: zenoh.Session, key: str, timeout_s: float = 10.0) -> bool:
    """Until ``session`` knows of a subscriber on ``key`` (a probe publisher's matching status;
    every publisher of the session on that key sees the same routes)."""
    probe = session.declare_publisher(key)
    try:
        return wait_matching(probe, timeout_s)
    finally:
        probe.undeclare()


# ---- soak tests ------------------------------------------------------------------------------

SOAK_TRIALS_VARIABLE = "SOFTFUSE_SOAK_TRIALS"


def soak_trials(default: int) -> int:
    """How many times a ``soak`` test repeats its trial: ``$SOFTFUSE_SOAK_TRIALS`` (``make
    soak`` sets 20, the issue's count), else ``default``, a small count that still catches a
    regression in the default run."""
    text = os.environ.get(SOAK_TRIALS_VARIABLE, "").strip()
    if not text:
        return default
    try:
        trials = int(text)
    except ValueError as exc:
        raise pytest.UsageError(f"{SOAK_TRIALS_VARIABLE}={text!r}: expected a whole number "
                                "of trials") from exc
    if trials < 1:
        raise pytest.UsageError(f"{SOAK_TRIALS_VARIABLE}={text!r}: expected at least 1")
    return trials


def assert_same_readings(got: list, expected: list) -> None:
    """Two lists of the arm's sensor readings (None: dropped) equal field by field, to the
    bit (sim.chain_sensors' reading types: slots of arrays)."""
    assert len(got) == len(expected)
    for a, b in zip(got, expected, strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            for name in a.__slots__:
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
