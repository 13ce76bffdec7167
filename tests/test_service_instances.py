"""Several instances of one service on a host (``"valves.1"``), and an arm segment's emulated
valve chips (issue 17, item 6): host-spec parsing, the process name the supervisor hands its
children, each instance's own Health, segment j's MCP4728 and ADS1263 in the simulator."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import msgpack
import pytest
import zenoh

from conftest import HealthWatch, free_port, peer, wait_until
from drivers.ads1263 import AINCOM, Ads1263
from drivers.errors import DeviceNotFound
from drivers.mcp4728 import Itv1030, Mcp4728
from orchestration.hosts import host_processes, host_spec, load_deployment
from orchestration.supervisor import Child, Supervisor, wait_for_tcp
from schemas import SegmentTruth, SimChainTruth, decode_as, keys
from schemas.config_files import ConfigError
from schemas.golden import expected_path
from services.runtime.node import PROCESS_NAME_ENV, process_name
from services.runtime.session import open_session
from sim.rigs.chain_imu import ChainTruthFollower
from sim.rigs.valves import SegmentChambers, ValveRig

HOSTS = """\
robot = "inst"
[hosts.pi]
services = {services}
zenoh = {{ mode = "client", connect = ["tcp/127.0.0.1:7447"] }}
[hosts.pi.params."valves.1"]
segment = 1
[hosts.pi.params."valves.2"]
segment = 2
dac_address = 0x61
"""


def _deployment(tmp_path, services: str):  # noqa: ANN202
    path = tmp_path / "hosts.toml"
    path.write_text(HOSTS.format(services=services))
    deployment, source = load_deployment(path)
    return deployment, source


def _sets(argv: list[str]) -> list[str]:
    return [argv[i + 1] for i, flag in enumerate(argv) if flag == "--set"]


def test_two_instances_of_one_service_are_two_processes_with_their_own_params(tmp_path):
    deployment, source = _deployment(tmp_path, '["valves.1", "valves.2", "monitor"]')
    spec = host_spec(deployment, "pi", source)
    processes = dict(host_processes(deployment, "pi", spec))
    assert list(processes) == ["valves.1", "valves.2", "monitor"]
    for name in ("valves.1", "valves.2"):
        # the catalog's service runs, under the instance's name and parameters
        assert processes[name][3:5] == ["run", "valves"], processes[name]
    assert _sets(processes["valves.1"]) == ["segment=1"]
    assert _sets(processes["valves.2"]) == ["segment=2", "dac_address=97"]
    assert _sets(processes["monitor"]) == []


@pytest.mark.parametrize("services, says", [
    ('["valvez.1"]', "no service named 'valvez'"),
    ('["valves.1/2"]', "instance '1/2' of 'valves.1/2' must be letters, digits"),
    ('["valves."]', "instance '' of 'valves.' must be"),
    ('["valves.a.b"]', "instance 'a.b' of 'valves.a.b' must be"),
    ('[".1"]', "service name '' of '.1' is not a valid key segment"),
    ('["valves.1", "valves.1"]', "'valves.1' listed twice"),
])
def test_a_bad_instance_is_a_configuration_error_naming_the_hosts_services(tmp_path, services,
                                                                             says):
    deployment, source = _deployment(tmp_path, services)
    with pytest.raises(ConfigError) as info:
        host_spec(deployment, "pi", source)
    assert info.value.field == "hosts.pi.services", info.value
    assert says in info.value.problem, info.value.problem
    assert info.value.source == source


def test_split_instance():
    assert keys.split_instance("valves") == ("valves", "")
    assert keys.split_instance("valves.seg-2_b") == ("valves", "seg-2_b")
    assert keys.health("valves.1") == "health/valves.1"
    assert keys.message_type(keys.health("valves.1")).__name__ == "Health"


@pytest.mark.parametrize("env, expected", [
    ({}, "valves"),
    ({PROCESS_NAME_ENV: "valves"}, "valves"),
    ({PROCESS_NAME_ENV: "valves.2"}, "valves.2"),
    ({PROCESS_NAME_ENV: "monitor.2"}, "valves"),  # another service's name: inherited
    ({PROCESS_NAME_ENV: "valves.a/b"}, "valves"),  # not a name at all
])
def test_a_node_takes_its_instance_name_only_for_its_own_service(env, expected):
    assert process_name("valves", env) == expected


def test_the_supervisor_tells_each_child_its_name(tmp_path):
    """Real children: each writes the name it was given to a file."""
    script = ("import os, sys; open(sys.argv[1], 'w').write(os.environ.get("
              f"{PROCESS_NAME_ENV!r}, '-'))")
    children = [Child(name, [sys.executable, "-c", script, str(tmp_path / name)])
                for name in ("valves.1", "valves.2", "monitor")]
    supervisor = Supervisor(children)
    supervisor.start_all()
    try:
        for child in children:
            child.process.wait(timeout=10)
    finally:
        supervisor.stop_all()
    assert {c.name: (tmp_path / c.name).read_text() for c in children} == {
        "valves.1": "valves.1", "valves.2": "valves.2", "monitor": "monitor"}


@pytest.mark.timeout(60)
def test_each_instance_publishes_its_own_health_and_liveliness(tmp_path):
    """``softfuse up`` of a host with a router and two valve instances (emulated chips): the
    two processes' Health arrive on health/valves.1 and health/valves.2, each naming itself,
    with distinct pids, and each holds its own liveliness token."""
    port = free_port()
    path = tmp_path / "hosts.toml"
    path.write_text(
        f'robot = "inst{port}"\n[hosts.box]\nrouter = ["tcp/127.0.0.1:{port}"]\n'
        'services = ["valves.1", "valves.2"]\nemulated = true\n'
        f'zenoh = {{ mode = "client", connect = ["tcp/127.0.0.1:{port}"] }}\n'
        '[hosts.box.params."valves.1"]\nsegment = 1\n'
        '[hosts.box.params."valves.2"]\nsegment = 2\n')
    proc = subprocess.Popen([sys.executable, "-m", "orchestration.cli", "up", "box",
                             "--hosts", str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    watch = HealthWatch()
    keys_heard: set[str] = set()

    def on_health(sample: zenoh.Sample) -> None:
        keys_heard.add(keys.relative_key(str(sample.key_expr)))
        watch.on_sample(sample)

    try:
        assert wait_for_tcp(f"tcp/127.0.0.1:{port}", 10.0, threading.Event())
        robot = f"inst{port}"
        with open_session(peer(connect=[f"tcp/127.0.0.1:{port}"])) as session:
            sub = session.declare_subscriber(keys.full_key(robot, "health/*"), on_health)
            try:
                # until each has said what it published (its first Health may come before)
                assert wait_until(lambda: all(watch.get(n) and watch.get(n).published
                                              for n in ("valves.1", "valves.2")),
                                  30.0), (keys_heard, proc.poll())
                alive = {keys.relative_key(str(r.ok.key_expr)) for r in session.liveliness()
                         .get(keys.full_key(robot, "alive/*"), timeout=5.0) if r.ok}
            finally:
                sub.undeclare()
        one, two = watch.get("valves.1"), watch.get("valves.2")
        assert {"health/valves.1", "health/valves.2"} <= keys_heard
        assert "health/valves" not in keys_heard  # no instance falls back to the plain key
        assert one.pid != two.pid and one.host == two.host == "box"
        assert {"alive/valves.1", "alive/valves.2"} <= alive, alive
        # each instance runs its own segment's keys
        assert any(k.endswith("segment/1/valves/status") for k in one.published), one.published
        assert any(k.endswith("segment/2/valves/status") for k in two.published), two.published
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            out = proc.communicate(timeout=15)[0]
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert "started valves.1" in out and "started valves.2" in out, out[-2000:]
    assert "Traceback" not in out, out[-3000:]


# ---- an arm segment's emulated valve chips --------------------------------------------------

def _truth(pressures: list[tuple[float, float, float]]) -> SimChainTruth:
    return SimChainTruth(
        t_ns=time.time_ns(), segments=[
            SegmentTruth(bend_x_rad=0.0, bend_y_rad=0.0, rate_x_rps=0.0, rate_y_rps=0.0,
                         accel_x_rps2=0.0, accel_y_rps2=0.0, pressure_pa=p)
            for p in pressures],
        tip_position_m=(0.0, 0.0, 0.4))


def test_a_segments_valve_rig_answers_at_its_address_and_reads_its_own_chambers():
    """Segment 2's chips through the real drivers: the MCP4728 at 0x61 (none at 0x60), whose
    outputs are segment 2's set points; the ADS1263's monitors follow segment 2's chambers of
    sim/chain_truth, not segment 1's or 3's."""
    follower = ChainTruthFollower()
    published: list[tuple[float, float, float]] = []
    itv = Itv1030()
    rig = ValveRig(SegmentChambers(follower, 2), itv, [2, 3, 4], [0, 1, 2], published.append,
                   dac_address=0x61)
    dac = Mcp4728(rig.bus, "emulated", address=0x61)
    dac.probe()
    dac.write_volts_many({0: 1.0, 1: 2.0, 2: 2.5})
    assert published == [(819 / 4096 * 0.5e6, 1638 / 4096 * 0.5e6, 250000.0)]
    with pytest.raises(DeviceNotFound, match="no MCP4728 answers"):
        Mcp4728(rig.bus, "emulated", address=0x60).probe()
    follower.on_truth("sim/chain_truth", _truth([(1e4, 2e4, 3e4), (1.2e5, 4e4, 2.1e5),
                                                 (5e4, 5e4, 5e4)]))
    adc = Ads1263(rig.spi, "emulated")
    adc.configure(data_rate_sps=2400.0)
    codes = adc.scan([(ain, AINCOM) for ain in (2, 3, 4)])
    read = [itv.pressure_from_monitor(adc.volts(c)) for c in codes]
    assert read == pytest.approx([1.2e5, 4e4, 2.1e5], abs=200.0)  # 24-bit ADC, 5 V reference


def test_segment_chambers_before_any_truth_or_beyond_the_arm():
    follower = ChainTruthFollower()
    assert SegmentChambers(follower, 1).state_at(time.time()) is None
    follower.on_truth("sim/chain_truth", _truth([(1.0, 2.0, 3.0)]))
    assert SegmentChambers(follower, 1).state_at(time.time()).pressure_pa == (1.0, 2.0, 3.0)
    assert SegmentChambers(follower, 2).state_at(time.time()) is None


def test_a_chain_truth_from_before_the_pressures_decodes_with_zeros():
    """SegmentTruth.pressure_pa was added with a default: a truth without it still decodes."""
    old = json.loads(expected_path("SimChainTruth").read_text())
    for s in old["segments"]:
        del s["pressure_pa"]
    m = decode_as(SimChainTruth, msgpack.packb(old))
    assert [s.pressure_pa for s in m.segments] == [(0.0, 0.0, 0.0)] * 2
    assert keys.message_type(keys.segment_sim_regulators(3)).__name__ == "PressureCommand"
    assert keys.segment_sim_regulators(3) == "segment/3/sim/regulators"
    with pytest.raises(ValueError, match="segment number"):
        keys.segment_sim_regulators(5)


def _run_exit(argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *argv, "--mode", "peer", "--no-multicast-scouting"],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("segment, says", [
    (0, "segment: expected 1..3 (a segment of arm3_circle's arm of 3), got 0"),
    (4, "segment: expected 1..3 (a segment of arm3_circle's arm of 3), got 4"),
])
def test_an_arms_valve_service_must_drive_one_of_its_segments(segment, says):
    done = _run_exit(["-m", "sim.emulated_host", "valves", "--emulate",
                      'arm_scenario="arm3_circle"', "--set", f"segment={segment}"])
    assert done.returncode == 2, done.stderr
    assert says in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_an_emulated_dac_address_outside_the_chips_is_named():
    done = _run_exit(["-m", "sim.emulated_host", "valves", "--set", "dac_address=0x70"])
    assert done.returncode == 2, done.stderr
    assert "dac_address: expected 0x60..0x67" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


def test_the_world_takes_the_valves_set_points_closed_loop_only():
    done = _run_exit(["-m", "sim.emulated_host", "chain_world", "--set",
                      'scenario="arm3_open"', "--set", 'setpoints="valves"'])
    assert done.returncode == 2, done.stderr
    assert "setpoints: scenario 'arm3_open' is open loop" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize("params, field, says", [
    ("", 'params."valves.2".segment', "each drive one segment: expected 1..4, got 0"),
    ("segment = 1", 'params."valves.2".segment', "1 is valves.1's too"),
    ('segment = 2\ndac_bus = "/dev/i2c-1"\n[hosts.pi.params."valves.3"]\nsegment = 3\n'
     'dac_bus = "/dev/i2c-1"', 'params."valves.3".dac_address',
     "('/dev/i2c-1', 96) is valves.2's too"),
    ('segment = 2\ndac_address = 0x61\nadc_bus = "/dev/spidev0.0"\n'
     '[hosts.pi.params."valves.3"]\nsegment = 3\ndac_address = 0x62\n'
     'adc_bus = "/dev/spidev0.0"', 'params."valves.3".adc_lines',
     "('/dev/spidev0.0', 22) is valves.2's too"),
])
def test_valve_instances_on_one_host_each_need_their_own_segment_and_chips(tmp_path, params,
                                                                            field, says):
    """Two valve services on one MCP4728 would fight over its outputs (one's watchdog vent
    undoing the other's commands): several on one host each name a segment and, on real
    buses, a DAC and a monitor ADC no other has (an emulated bus is each process's own)."""
    path = tmp_path / "hosts.toml"
    path.write_text(f"""\
robot = "inst"
[hosts.pi]
services = ["valves.1", "valves.2", "valves.3"]
zenoh = {{ mode = "client", connect = ["tcp/127.0.0.1:7447"] }}
[hosts.pi.params."valves.1"]
segment = 1
[hosts.pi.params."valves.2"]
{params}
""")
    deployment, source = load_deployment(path)
    with pytest.raises(ConfigError) as info:
        host_spec(deployment, "pi", source)
    assert info.value.field == f"hosts.pi.{field}", info.value
    assert says in info.value.problem, info.value.problem
