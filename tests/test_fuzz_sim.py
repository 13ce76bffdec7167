"""Bad input against the whole running system: ``softfuse sim`` (every service a process) while
a fuzzer puts over 10,000 malformed, truncated, mistyped and extreme messages on every key the
services subscribe to. No service crashes or restarts, every bad message is counted in Health,
the valid traffic carries on (the estimate stays accurate, nothing of it is lost), and the
valves never exceed p_max."""

from __future__ import annotations

import json
import random
import threading
import time

import msgpack
import zenoh

from conftest import free_port, kill_sim, start_sim, wait_until
from model.parameters import PSI_TO_PA
from orchestration.hosts import default_hosts_text
from schemas import SchemaError, decode, encode, keys
from schemas.examples import EXAMPLES
from services.runtime.config import ZenohSettings
from services.runtime.session import open_session
from sim.scenario import default_scenarios_path

#: every key a service of the sim host subscribes to
FUZZED = ("imu/angles", "wire/sample", "valves/measured", "mocap/angle", "state/estimate",
          "control/reference", "valves/command", "valves/estop", "sim/truth", "sim/regulators")
PER_KEY = 1100  # 11,000 in all


def _bad_variants(relative_key: str, rng: random.Random) -> list[bytes]:
    """Malformed versions of the key's golden message; every one fails to decode."""
    cls = keys.message_type(relative_key)
    good = encode(EXAMPLES[cls])
    fields = msgpack.unpackb(good)
    out: list[bytes] = []
    wrong_values = ["text", [1, 2, 3], {"a": 1}, None, True, -1, 2**64 - 1, b"\x00\xff"]
    while len(out) < PER_KEY:
        kind = rng.randrange(8)
        d = dict(fields)
        if kind == 0:  # truncated
            data = good[: rng.randrange(len(good))]
        elif kind == 1:  # random bytes
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80)))
        elif kind == 2:  # a field of the wrong type
            d[rng.choice(list(d))] = rng.choice(wrong_values)
            data = msgpack.packb(d)
        elif kind == 3:  # a field missing
            del d[rng.choice([k for k in d if k not in ("v", "seq")] or list(d))]
            data = msgpack.packb(d)
        elif kind == 4:  # another version
            d["v"] = rng.choice([0, 2, 99, -5])
            data = msgpack.packb(d)
        elif kind == 5:  # non-finite or absurd numbers where floats go
            floats = [k for k, v in d.items() if isinstance(v, float)]
            vectors = [k for k, v in d.items() if isinstance(v, list) and v
                       and isinstance(v[0], float)]
            bad = rng.choice([float("nan"), float("inf"), -float("inf")])
            if floats and (not vectors or rng.random() < 0.5):
                d[rng.choice(floats)] = bad
            elif vectors:
                k = rng.choice(vectors)
                d[k] = [bad] * len(d[k])
            else:
                d["t_ns"] = -1
            data = msgpack.packb(d)
        elif kind == 6:  # arrays of the wrong length
            vectors = [k for k, v in d.items() if isinstance(v, list)]
            if vectors:
                k = rng.choice(vectors)
                d[k] = list(d[k]) + [0.0] * rng.randrange(1, 5)
            else:
                d = [d]  # a map where... an array
            data = msgpack.packb(d)
        else:  # not a map at all
            data = msgpack.packb(rng.choice([[1, 2], "message", 3.5, None]))
        try:
            decode(keys.full_key("trunk", relative_key), data)
        except SchemaError:
            out.append(data)
    return out


def test_fuzzing_every_subscribed_key_of_a_running_sim(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    hosts = tmp_path / "hosts.toml"
    hosts.write_text(default_hosts_text(port))
    scenarios = tmp_path / "short.toml"
    scenarios.write_text(default_scenarios_path().read_text()
                         .replace("duration_s = 60.0", "duration_s = 30.0"))
    sim = start_sim("--scenario", "sine25", "--scenarios", str(scenarios), "--hosts", str(hosts),
                    "--duration", "30", "--json")
    rng = random.Random(20261214)
    payloads = {k: _bad_variants(k, rng) for k in FUZZED}
    max_output = [0.0]
    lock = threading.Lock()

    def on_valves(sample: zenoh.Sample) -> None:
        m = decode(str(sample.key_expr), sample.payload.to_bytes())
        values = m.pressure_pa if hasattr(m, "pressure_pa") else m.output_pa
        with lock:
            max_output[0] = max(max_output[0], *values)

    try:
        with open_session(ZenohSettings(mode="client", connect=[endpoint]), threading.Event()) \
                as session:
            assert session is not None
            subs = [session.declare_subscriber(keys.full_key("trunk", k), on_valves)
                    for k in ("sim/regulators", "valves/status")]
            seen = []
            health = session.declare_subscriber(keys.full_key("trunk", "health/plant"),
                                                lambda s: seen.append(s))
            assert wait_until(lambda: bool(seen), 30.0)  # the last service is up
            time.sleep(3.0)
            # BLOCK: the fuzzer's own queue must not drop what it sends (DROP, the default,
            # sheds bursts when the machine is busy), or the counts could not be exact
            publishers = {k: session.declare_publisher(
                keys.full_key("trunk", k), congestion_control=zenoh.CongestionControl.BLOCK)
                for k in FUZZED}
            # a new publisher sends nothing until it has heard of a subscriber: wait for the
            # routes, so that every bad message reaches the services that should count it
            assert wait_until(lambda: all(p.matching_status.matching
                                          for p in publishers.values()), 10.0)
            for i in range(PER_KEY):
                for k in FUZZED:
                    publishers[k].put(payloads[k][i])
                if i % 50 == 0:
                    time.sleep(0.02)
            for p in publishers.values():
                p.undeclare()
            health.undeclare()
            out, err = sim.communicate(timeout=120)
            for s in subs:
                s.undeclare()
    finally:
        kill_sim(sim)
    assert sim.returncode == 0, err[-3000:]
    assert "Traceback" not in err
    result = json.loads(out.strip().splitlines()[-1])
    sent_total = sum(len(v) for v in payloads.values())
    assert sent_total >= 10_000
    errors = result["decode_errors"]
    print(f"\nfuzz: {sent_total} malformed messages on {len(FUZZED)} keys; counted: {errors}; "
          f"rmse {result['rmse_deg']}, max valve output {max_output[0] / PSI_TO_PA:.2f} psi")
    # every fuzzed key is counted, exactly, by each service that subscribes to it
    for k in FUZZED:
        full = keys.full_key("trunk", k)
        counts = [per_key[full] for per_key in errors.values() if full in per_key]
        assert counts, f"no service counted the bad messages on {k}"
        assert all(c == PER_KEY for c in counts), (k, counts)
    # nothing crashed (a service that fails logs one ERROR line: shown if one did)
    assert result["restarts"] == {}, [ln for ln in err.splitlines() if " ERROR " in ln][-10:]
    # valid traffic unaffected: nothing lost, the estimate as good as without the fuzz
    for key, row in result["messages"].items():
        if "health" not in key:
            assert row["dropped"] == 0, (key, row)
    assert result["rmse_deg"]["rekf"] < 0.3
    assert 0.0 < max_output[0] <= 35.0 * PSI_TO_PA
