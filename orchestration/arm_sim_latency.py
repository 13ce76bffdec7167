"""``softfuse sim --robot-file``'s latencies for ``softfuse bench --chain`` (issue 17's cost
table: sim latency p99 against N, as for N = 1).

``sim_latency(n, folder, sim_s)`` runs ``softfuse sim --robot-file`` of N segments
(analysis.chain_bench.write_repeated_robot: arm3's segment N times) on a closed-loop tip circle
(analysis.chain_bench.circle_scenario_file) for ``sim_s`` simulated seconds, as a process of its
own on a free router port and robot name of its own (the packaged hosts file so changed: no
cross-talk with another sim), and returns its JSON's ``latency_ms``: acquisition of the newest
sample -> estimate published and -> the valves' DAC written, p50 and p99 [ms]. Real time:
what else the machine runs shows in it.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

from analysis.chain_bench import circle_scenario_file, write_repeated_robot
from orchestration.hosts import default_hosts_text


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sim_latency(n_segments: int, folder: Path, sim_s: float) -> dict:
    """``softfuse sim --robot-file`` of N segments on the circle (``circle_scenario_file``)
    for ``sim_s``, as a process of its own on a free router port and robot name: its JSON's
    ``latency_ms`` (p50 and p99 of acquisition -> estimate and -> DAC written, ms) and its
    tip tracking, or ``{"error": ..}`` naming what failed."""
    robot = write_repeated_robot(n_segments, folder)
    scenarios = circle_scenario_file(robot, n_segments, folder)
    port = _free_port()
    hosts = folder / f"hosts_x{n_segments}.toml"
    hosts.write_text(default_hosts_text(port, f"bench{port}"))
    argv = [sys.executable, "-m", "orchestration.cli", "sim", "--robot-file", str(robot),
            "--scenarios", str(scenarios), "--scenario", f"circle_x{n_segments}",
            "--duration", str(sim_s), "--hosts", str(hosts), "--json"]
    try:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=120 + 3 * sim_s)
    except subprocess.TimeoutExpired:
        return {"error": f"softfuse sim --robot-file (N = {n_segments}) did not finish"}
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or not lines:
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": f"softfuse sim --robot-file (N = {n_segments}) exited "
                         f"{done.returncode}: {tail}"}
    report = json.loads(lines[-1])
    return {"latency_ms": report.get("latency_ms", {}),
            "tip_tracking_rmse_mm": report.get("tip_tracking_rmse_mm")}
