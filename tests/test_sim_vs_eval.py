"""The distributed run must not degrade the estimate: ``softfuse sim`` against ``softfuse eval``
on the same scenario and seed (every service a separate process over a real router)."""

from __future__ import annotations

import json
import subprocess
import sys

from conftest import free_port
from orchestration.evaluation import evaluate
from orchestration.hosts import default_hosts_text
from sim.scenario import default_scenarios_path, load_scenarios


def test_distributed_estimate_matches_the_offline_one(tmp_path):
    scenarios = tmp_path / "short.toml"
    scenarios.write_text(
        default_scenarios_path().read_text().replace("duration_s = 60.0", "duration_s = 20.0")
    )
    hosts = tmp_path / "hosts.toml"
    hosts.write_text(default_hosts_text().replace("127.0.0.1:7447", f"127.0.0.1:{free_port()}"))
    run = subprocess.run(
        [sys.executable, "-m", "orchestration.cli", "sim", "--scenario", "sine25",
         "--scenarios", str(scenarios), "--hosts", str(hosts), "--duration", "20", "--json"],
        capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    distributed = out["rmse_deg"]["rekf"]
    offline = evaluate(load_scenarios(scenarios)["sine25"], ["rekf"]).rmse_deg["rekf"]
    print(f"\nsine25, 20 s: distributed {distributed:.3f} deg, offline {offline:.3f} deg")
    assert abs(distributed - offline) <= max(0.2 * offline, 0.1)
    messages = out["messages"]
    for key in ("imu/angles", "wire/sample", "valves/measured", "state/estimate", "sim/truth"):
        row = messages[f"softfuse/trunk/{key}"]
        assert row["sent"] > 1000 and row["dropped"] == 0, (key, row)
