"""The chain fusion service as a process over a real router, fed an arm's simulated sensors.

The arm3_open world (sim.chain_scenario: the true arm, its IMUs, wires and set points) is
published in real time on the arm's keys by this test, stamped on the wall clock; the service
(``softfuse run chain_fusion``) must estimate every segment as the in-process evaluation does.
"""

from __future__ import annotations

import math
import threading
import time

import msgspec
import numpy as np
import pytest

from conftest import HealthWatch, Received, _spawn, _stop, reap, wait_matching, wait_until
from model.chain_dynamics import forward_kinematics
from orchestration.supervisor import wait_for_tcp
from schemas import (
    ChainEstimate,
    ImuRaw,
    PressureCommand,
    SegmentWires,
    encode,
    keys,
)
from services.fusion.chain_service import RoundAssembler, imu_rows
from services.runtime.config import ZenohSettings
from services.runtime.session import open_session
from sim.chain_scenario import chain_scenario_named, simulate, twist_pressures_pa

ROBOT = "chaintest"
DURATION_S = 14.0
SETTLE_S = 3.0  # the rest calibration (1.5 s) and the filter's first second


def test_a_round_is_offered_once_complete_and_in_stamp_order():
    offered = []
    rounds = RoundAssembler(3, 2, lambda t, rows: offered.append((t, rows.copy())), 0.1)
    rounds.add(2_000_000_000, 0, (1.0, 1.0))
    rounds.add(1_000_000_000, 1, (2.0, 2.0))  # an older round, started later
    assert offered == []
    for row in (0, 2):
        rounds.add(1_000_000_000, row, (3.0, 3.0))
    assert [t for t, _ in offered] == [1.0]  # complete: offered; the newer one still waits
    rounds.add(2_000_000_000, 1, (4.0, 4.0))
    # a round 0.1 s newer than an incomplete one pushes it out, its missing row not finite
    rounds.add(2_200_000_000, 0, (5.0, 5.0))
    assert [t for t, _ in offered] == [1.0, 2.0]
    assert np.isnan(offered[1][1][2]).all() and rounds.partial == 1
    rounds.add(2_000_000_000, 2, (6.0, 6.0))  # its missing row, too late
    assert rounds.late == 1 and len(offered) == 2


def test_the_rounds_of_two_hosts_go_out_merged_in_stamp_order():
    """Devices on two hosts (rows 0-1 and 2-3), each stamping its rounds on its own clock 3 ms
    apart, their messages arriving out of stamp order across the hosts: each round is offered
    complete, in stamp order, none late and none partial; while a host is silent for less
    than ``wait_s`` the other's rounds wait for it, then go out at once; a round missing a row
    of its host is partial."""
    offered = []
    rounds = RoundAssembler(4, 1, lambda t, rows: offered.append((t, rows.copy())), 0.1,
                            groups=[[0, 1], [2, 3]])
    ms = 1_000_000
    for k in range(1, 6):                     # host B 3 ms behind host A, heard later
        a, b = 10 * k * ms, 10 * k * ms - 3 * ms
        for row in (0, 1):
            rounds.add(a, row, (float(k),))
        for row in (2, 3):
            rounds.add(b, row, (-float(k),))
    stamps = [t for t, _ in offered]
    assert stamps == sorted(stamps) and rounds.late == 0 and rounds.partial == 0
    assert len(offered) == 9                  # host A's newest waits for host B's next
    for _, rows in offered:
        have = np.isfinite(rows[:, 0])
        assert have.tolist() in ([True, True, False, False], [False, False, True, True])
    for k in range(6, 10):                    # host B silent for less than wait_s:
        for row in (0, 1):                    # A's rounds wait for it
            rounds.add(10 * k * ms, row, (float(k),))
    assert [t for t, _ in offered][-1] == pytest.approx(0.047)
    for row in (0, 1):                        # B silent longer: A's rounds go out at once
        rounds.add(200 * ms, row, (9.0,))
    assert [t for t, _ in offered][-6:] == pytest.approx([0.05, 0.06, 0.07, 0.08, 0.09, 0.2])
    rounds.add(210 * ms, 0, (1.0,))           # host A's round without its row 1
    rounds.add(320 * ms, 0, (1.0,))
    assert rounds.partial == 1 and rounds.late == 0


def test_host_groups_must_hold_every_device_once():
    from schemas.config_files import ConfigError
    from services.fusion.chain_service import partition

    devices = ["base", "end1", "end2", "end3"]
    assert partition([["base", "end1"], ["end2", "end3"]], devices, "imu_groups", "t") == [
        [0, 1], [2, 3]]
    for bad in ([["base", "end1"], ["end2"]], [["base", "end1", "end2"], ["end2", "end3"]],
                [["base", "end9"], ["end1", "end2", "end3"]]):
        with pytest.raises(ConfigError, match="imu_groups"):
            partition(bad, devices, "imu_groups", "t")


def test_imu_devices_of_an_arm():
    assert imu_rows(3) == {"base": 0, "end1": 1, "end2": 2, "end3": 3}
    assert imu_rows(1) == {"base": 0, "end1": 1, "tip": 1}


@pytest.mark.timeout(120)
def test_the_chain_fusion_service_estimates_an_arm_from_its_keys(endpoint):
    scenario = msgspec.structs.replace(chain_scenario_named("arm3_open"),
                                       duration_s=DURATION_S)
    run = simulate(scenario, sensors=True)
    robot = scenario.model_robot()
    n = robot.chain.n_segments
    angles = np.array([s.chamber_angles_rad for s in robot.chain.segments])
    ticks = np.arange(0.0, DURATION_S, 1.0 / scenario.control_rate_hz)
    set_points = twist_pressures_pa(ticks, scenario, angles)
    events = sorted(
        [(r.t_stamp_s, 0, "imu", r) for r in run.imu if r is not None]
        + [(r.t_stamp_s, 1, "wire", r) for r in run.wire if r is not None]
        + [(t, 2, "pressure", p) for t, p in zip(ticks, set_points, strict=True)],
        key=lambda e: (e[0], e[1]))
    devices = ["base", *(f"end{j}" for j in range(1, n + 1))]

    router = _spawn("router", "--listen", endpoint)
    procs = [router]
    estimates = Received()
    try:
        assert wait_for_tcp(endpoint, 10.0, threading.Event())
        fusion = _spawn("run", "chain_fusion", "--robot", ROBOT, "--mode", "client",
                        "--connect", endpoint, "--set", f'robot_file="{scenario.robot}"')
        procs.append(fusion)
        watch = HealthWatch()
        with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session:
            subs = [session.declare_subscriber(keys.full_key(ROBOT, keys.CHAIN_ESTIMATE),
                                               estimates.on_sample),
                    session.declare_subscriber(f"softfuse/{ROBOT}/health/*", watch.on_sample)]
            imu_pubs = [session.declare_publisher(keys.full_key(ROBOT, keys.imu_raw(d)))
                        for d in devices]
            wire_pubs = [session.declare_publisher(keys.full_key(ROBOT, keys.segment_wire(j)))
                         for j in range(1, n + 1)]
            valve_pubs = [session.declare_publisher(
                keys.full_key(ROBOT, keys.segment_valves(j, "applied")))
                for j in range(1, n + 1)]
            assert wait_until(lambda: watch.get("chain_fusion") is not None, 20.0), \
                fusion.stdout.read() if fusion.poll() is not None else "no Health"
            assert all(wait_matching(p) for p in imu_pubs + wire_pubs + valve_pubs)
            t0_ns = time.time_ns() + 200_000_000
            for t_s, _, kind, r in events:
                t_ns = t0_ns + int(round(t_s * 1e9))
                time.sleep(max(0.0, (t_ns - time.time_ns()) * 1e-9))
                if kind == "imu":
                    for i, pub in enumerate(imu_pubs):
                        pub.put(encode(ImuRaw(
                            t_ns=t_ns, device=devices[i],
                            accel_mps2=tuple(map(float, r.accel_mps2[i])),
                            gyro_rps=tuple(map(float, r.gyro_rps[i])))))
                elif kind == "wire":
                    for j, pub in enumerate(wire_pubs):
                        codes = (0, 0, 0)
                        pub.put(encode(SegmentWires(
                            t_ns=t_ns, segment=j + 1,
                            lengths_m=tuple(map(float, r.lengths_m[j])), raw_codes=codes)))
                else:
                    for j, pub in enumerate(valve_pubs):
                        pub.put(encode(PressureCommand(
                            t_ns=t_ns, pressure_pa=tuple(map(float, r[j])), t_source_ns=0)))
            time.sleep(0.3)
            health = watch.get("chain_fusion")
            for sub in subs:
                sub.undeclare()
        assert fusion.poll() is None, fusion.stdout.read()
        assert _stop(fusion) < 5.0
    finally:
        reap(procs)

    got: list[ChainEstimate] = estimates.all()
    t_est = np.array([(e.t_ns - t0_ns) * 1e-9 for e in got])
    # one estimate per 1 / 50 s of the run (the publisher's stalls on this machine aside)
    assert len(got) >= 0.8 * 50 * DURATION_S, len(got)
    assert got[-1].calibrated and all(len(e.segments) == n for e in got)
    after = t_est >= SETTLE_S
    q_est = np.array([[c for s in e.segments for c in (s.bend_x_rad, s.bend_y_rad)]
                      for e in got])[after]
    q_true = np.stack([np.interp(t_est[after], run.t_s, run.q_rad[:, i])
                       for i in range(2 * n)], axis=1)
    bend_err_deg = np.degrees(np.hypot(*(q_est - q_true).reshape(-1, n, 2).transpose(2, 0, 1)))
    rmse = np.sqrt(np.mean(bend_err_deg ** 2, axis=0))
    bends = np.degrees(np.hypot(*q_true.reshape(-1, n, 2).transpose(2, 0, 1)))
    print(f"\nchain fusion service on arm3_open ({DURATION_S} s, {len(got)} estimates): "
          f"bend-vector RMSE per segment {np.round(rmse, 3)} deg, true bends up to "
          f"{np.round(bends.max(axis=0), 1)} deg; counters {health.counters}")
    assert bends.max() > 5.0  # the arm did bend
    assert (rmse <= 0.5).all(), rmse  # issue 17's target per segment
    assert health.counters.get("late.imu", 0) <= 0.01 * len(run.imu)
    assert health.counters.get("unknown_device", 0) == 0
    tip_est = np.array([e.tip_position_m for e in got])[after]
    tip_true = np.array([forward_kinematics(q, robot.chain)[-1][1] for q in q_true])
    tip_rmse_mm = 1e3 * math.sqrt(np.mean(np.sum((tip_est - tip_true) ** 2, axis=1)))
    print(f"tip position RMSE {tip_rmse_mm:.2f} mm")
    assert tip_rmse_mm <= 3.0  # issue 17's target on 0.2 m segments


def test_an_unknown_robot_file_is_a_configuration_error(endpoint):
    router = _spawn("router", "--listen", endpoint)
    try:
        assert wait_for_tcp(endpoint, 10.0, threading.Event())
        fusion = _spawn("run", "chain_fusion", "--robot", ROBOT, "--mode", "client",
                        "--connect", endpoint, "--set", 'robot_file="arm9"')
        out, _ = fusion.communicate(timeout=60)
    finally:
        router.kill()
        router.wait(timeout=10)
    assert fusion.returncode == 2, out
    assert "configuration error" in out and "no packaged robot 'arm9'" in out
    assert "arm2, arm3" in out and "Traceback" not in out
