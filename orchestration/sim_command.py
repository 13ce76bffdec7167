"""``softfuse sim``: the whole system on this machine against the simulated robot.

Starts the embedded router (tcp/127.0.0.1:7447, so other ``softfuse`` commands find it with no
flags) and every service of hosts.toml's ``sim`` host as separate processes, the same processes
``softfuse up`` starts on the robot; prints what flows every few seconds and a final table.

What runs today: the router, the plant (the true dynamics under an open-loop sine of pressure)
and the monitor. The sensors, fusion, control and valves join as their issues land.
"""

from __future__ import annotations

import json
import logging
import math
import signal
import sys
import threading
import time
from typing import Any

import zenoh

from orchestration.hosts import host_spec, load_deployment, router_command, service_command
from orchestration.supervisor import Child, Supervisor
from schemas import Health, SchemaError, SimTruth, decode, keys
from services.runtime.config import ZenohSettings
from services.runtime.session import open_session


class Observer:
    """Collects sim/truth and every Health over a client session."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.truth: SimTruth | None = None
        self.health: dict[str, Health] = {}
        self.undecodable = 0

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            message = decode(str(sample.key_expr), sample.payload.to_bytes())
        except SchemaError:
            with self.lock:
                self.undecodable += 1
            return
        with self.lock:
            if isinstance(message, SimTruth):
                self.truth = message
            elif isinstance(message, Health):
                self.health[message.service] = message

    def line(self, elapsed_s: float) -> str:
        with self.lock:
            truth, health = self.truth, dict(self.health)
        parts = [f"t = {elapsed_s:5.1f} s"]
        if truth is not None:
            parts.append(f"q = {math.degrees(truth.theta_rad):6.2f} deg")
            parts.append(f"p3 = {truth.pressure_pa[2] / 6894.757:5.1f} psi")
        for name, h in sorted(health.items()):
            rate = sum(h.rate_hz.values())
            parts.append(f"{name}: {rate:.0f} msg/s")
        return " | ".join(parts)

    def messages(self) -> dict[str, dict[str, int]]:
        """Per key: sent (publishers' Health), received and dropped (the monitor's)."""
        with self.lock:
            health = dict(self.health)
        table: dict[str, dict[str, int]] = {}
        for h in health.values():
            for key, n in h.published.items():
                if "/health/" not in key:
                    table.setdefault(key, {"sent": 0, "received": 0, "dropped": 0})["sent"] += n
        monitor = health.get("monitor")
        if monitor is not None:
            for key, n in monitor.received.items():
                if "/health/" in key:
                    continue
                row = table.setdefault(key, {"sent": 0, "received": 0, "dropped": 0})
                row["received"] = n
                row["dropped"] = monitor.dropped.get(key, 0)
        return table


def run_sim(duration_s: float, as_json: bool, hosts_file: str | None = None) -> int:
    deployment, source = load_deployment(hosts_file)
    spec = host_spec(deployment, "sim", source)
    children = []
    if spec.router:
        children.append(Child("router", router_command(spec)))
    children += [
        Child(name, service_command(deployment, "sim", spec, name)) for name in spec.services
    ]
    supervisor = Supervisor(children, spec.router[0] if spec.router else None)

    def on_signal(_signum: int, _frame: Any) -> None:
        supervisor.stop.set()

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    observer = Observer()
    started = time.monotonic()
    try:
        supervisor.start_all()
        if supervisor.stop.is_set():
            return 130
        if spec.router and not supervisor.router_up:
            print(f"softfuse sim: the router did not come up on {spec.router[0]} "
                  "(is another softfuse sim or router using that port?)", file=sys.stderr)
            return 1
        settings = ZenohSettings(mode="peer", connect=list(spec.zenoh.connect))
        with open_session(settings) as session:
            sub = session.declare_subscriber(keys.all_keys(deployment.robot), observer.on_sample)
            try:
                next_print = started + 2.0
                while not supervisor.stop.wait(0.1):
                    supervisor.poll()
                    now = time.monotonic()
                    if now >= next_print and not as_json:
                        print(observer.line(now - started), flush=True)
                        next_print += 2.0
                    if now - started >= duration_s:
                        break
                # services publish a last Health when they stop: stop them, then read it
                supervisor.stop_all()
                time.sleep(0.3)
            finally:
                sub.undeclare()
    finally:
        supervisor.stop_all()
    table = observer.messages()
    if as_json:
        print(json.dumps({"duration_s": round(time.monotonic() - started, 3), "messages": table}))
    else:
        print(f"\n{'key':44s} {'sent':>8s} {'received':>9s} {'dropped':>8s}")
        for key, row in sorted(table.items()):
            print(f"{key:44s} {row['sent']:8d} {row['received']:9d} {row['dropped']:8d}")
    return 0
