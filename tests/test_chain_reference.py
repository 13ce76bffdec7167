"""An arm's reference from the operator: ``softfuse reference --bends-deg`` / ``--tip-m`` on
chain/reference, followed by the chain_lqg service, as processes over a real router; the
contract's ChainReference modes."""

from __future__ import annotations

import math
import threading
import time

import msgpack
import numpy as np
import pytest

from conftest import HealthWatch, Received, _spawn, _stop, free_port, reap, wait_until
from model.parameters import PSI_TO_PA
from orchestration.supervisor import wait_for_tcp
from schemas import (
    ChainEstimate,
    ChainReferenceMode,
    SchemaError,
    SegmentEstimate,
    decode,
    encode,
    keys,
)
from schemas.golden import vector_path
from services.lqg.chain_control import ChainControlSettings, static_pressures
from services.runtime.config import ZenohSettings
from services.runtime.robot_file import load_robot
from services.runtime.session import open_session

ROBOT = "chainref"


def test_a_reference_from_before_the_modes_is_a_tip_reference():
    """mode and segments were added with defaults: the golden vector without them decodes as
    the tip reference it was; a segment's bend must be finite."""
    fields = msgpack.unpackb(vector_path("ChainReference").read_bytes())
    assert fields.pop("mode") == "tip" and fields.pop("segments") == []
    old = decode("softfuse/x/chain/reference", msgpack.packb(fields))
    assert old.mode == ChainReferenceMode.TIP and old.tip_position_m == (0.05, 0.0, 0.5625)
    fields.update(mode="bends", segments=[{"bend_x_rad": math.nan, "bend_y_rad": 0.0}])
    with pytest.raises(SchemaError, match="bend_x_rad"):
        decode("softfuse/x/chain/reference", msgpack.packb(fields))


def _still_arm(t_ns: int, seq: int) -> ChainEstimate:
    """arm3 straight and still, calibrated: what chain_fusion publishes of an arm at rest."""
    zero = SegmentEstimate(bend_x_rad=0.0, bend_y_rad=0.0, rate_x_rps=0.0, rate_y_rps=0.0,
                           covariance_rad2=(1e-6, 0.0, 0.0, 1e-6), bend_rad=0.0,
                           bend_sigma_rad=1e-3, direction_rad=0.0, direction_sigma_rad=math.pi,
                           mount_yaw_rad=0.0)
    return ChainEstimate(t_ns=t_ns, seq=seq, estimator="chain_ekf", segments=[zero] * 3,
                         tip_position_m=(0.0, 0.0, 0.6), calibrated=True,
                         t_newest_sample_ns=t_ns, t_published_ns=t_ns)


@pytest.mark.timeout(180)
def test_the_controller_follows_the_operators_bends_and_drops_a_wrong_arm():
    """chain_lqg (arm3) on a still arm's estimates: ``softfuse reference --bends-deg`` of one
    segment (another arm's, as a bends reference of no segment would be), or asking a segment
    for 95 deg, is dropped and counted (no command); of three segments bending toward 120, 240
    and 0 deg, each segment's highest chamber is the one the model's static pressures for that
    bend load most; ``--tip-m`` then steers the tip as before (commands flow)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _spawn("router", "--listen", endpoint)
    procs = [router]
    commands = [Received() for _ in range(3)]
    watch = HealthWatch()
    try:
        assert wait_for_tcp(endpoint, 10.0, threading.Event())
        lqg = _spawn("run", "chain_lqg", "--robot", ROBOT, "--mode", "client", "--connect",
                     endpoint, "--set", 'robot_file="arm3"')
        procs.append(lqg)
        stop = threading.Event()
        with open_session(ZenohSettings(mode="peer", connect=[endpoint],
                                        multicast_scouting=False)) as session:
            subs = [session.declare_subscriber(
                keys.full_key(ROBOT, keys.segment_valves(j + 1, "command")), r.on_sample)
                for j, r in enumerate(commands)]
            subs.append(session.declare_subscriber(keys.full_key(ROBOT, "health/*"),
                                                   watch.on_sample))
            estimates = session.declare_publisher(keys.full_key(ROBOT, keys.CHAIN_ESTIMATE))

            def publish_estimates() -> None:
                seq = 0
                while not stop.wait(0.02):
                    estimates.put(encode(_still_arm(time.time_ns(), seq)))
                    seq += 1

            feeder = threading.Thread(target=publish_estimates, daemon=True)
            feeder.start()
            try:
                assert wait_until(lambda: watch.get("chain_lqg") is not None, 30.0)

                def reference(*flags: str) -> None:
                    op = _spawn("reference", "--connect", endpoint, "--robot", ROBOT,
                                "--duration", "1.5", *flags)
                    out, _ = op.communicate(timeout=60)
                    assert op.returncode == 0 and "on chain/reference" in out, out

                reference("--bends-deg", "5", "120")           # one segment: not this arm
                assert wait_until(lambda: watch.get("chain_lqg").counters.get(
                    "reference_segments_mismatch", 0) > 0, 5.0)
                reference("--bends-deg", "5", "120", "95", "240", "5", "0")  # beyond 90 deg
                assert wait_until(lambda: watch.get("chain_lqg").counters.get(
                    "reference_out_of_range", 0) > 0, 5.0)
                assert all(not r.all() for r in commands)
                reference("--bends-deg", "5", "120", "5", "240", "5", "0")
                assert all(r.all() for r in commands)
                bends = np.radians([5.0, 5.0, 5.0])
                directions = np.radians([120.0, 240.0, 0.0])
                q_ref = np.ravel(np.stack([bends * np.cos(directions),
                                           bends * np.sin(directions)], axis=1))
                expected, _ = static_pressures(q_ref, load_robot("arm3").chain,
                                               ChainControlSettings().p_max_psi * PSI_TO_PA)
                for j, received in enumerate(commands):
                    last = np.array(received.all()[-1].pressure_pa)
                    assert int(np.argmax(last)) == int(np.argmax(expected[j])), (j, last,
                                                                                 expected[j])
                counts = [len(r.all()) for r in commands]
                reference("--tip-m", "0.02", "0.0", "0.59")
                assert all(len(r.all()) > c for r, c in zip(commands, counts, strict=True))
            finally:
                stop.set()
                feeder.join(timeout=5)
            for sub in subs:
                sub.undeclare()
        assert lqg.poll() is None, lqg.stdout.read()
        assert _stop(lqg) < 5.0
    finally:
        reap(procs)


def test_the_operator_command_refuses_what_is_not_one_reference():
    for flags, says in ((["--bends-deg", "5", "120", "5"], "a bend and a direction"),
                        (["--tip-m", "0", "0", "0.5", "--angle-deg", "3"], "give one of"),
                        ([], "give one of")):
        op = _spawn("reference", "--connect", "tcp/127.0.0.1:1", "--robot", ROBOT, *flags)
        out, _ = op.communicate(timeout=30)
        assert op.returncode == 2 and says in out and "Traceback" not in out, out
