"""The distributed run must not degrade the estimate: ``softfuse sim`` against ``softfuse eval``
on the same scenario and seed (every service a separate process over a real router)."""

from __future__ import annotations

import json
import subprocess
import sys

from analysis.evaluation import evaluate
from conftest import free_port
from orchestration.hosts import default_hosts_text
from sim.scenario import default_scenarios_path, load_scenarios


def _sim_json(tmp_path, scenario: str) -> tuple[dict, object]:
    """``softfuse sim --json`` for 20 s of ``scenario`` on a free port; and that scenario."""
    scenarios = tmp_path / "short.toml"
    scenarios.write_text(
        default_scenarios_path().read_text().replace("duration_s = 60.0", "duration_s = 20.0")
    )
    hosts = tmp_path / "hosts.toml"
    hosts.write_text(default_hosts_text(free_port()))
    run = subprocess.run(
        [sys.executable, "-m", "orchestration.cli", "sim", "--scenario", scenario,
         "--scenarios", str(scenarios), "--hosts", str(hosts), "--duration", "20", "--json"],
        capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    return json.loads(run.stdout.strip().splitlines()[-1]), load_scenarios(scenarios)[scenario]


def test_distributed_estimate_matches_the_offline_one(tmp_path):
    out, scenario = _sim_json(tmp_path, "sine25")
    distributed = out["rmse_deg"]["rekf"]
    offline = evaluate(scenario, ["rekf"]).rmse_deg["rekf"]
    print(f"\nsine25, 20 s: distributed {distributed:.3f} deg, offline {offline:.3f} deg")
    assert abs(distributed - offline) <= max(0.2 * offline, 0.1)
    messages = out["messages"]
    for key in ("imu/angles", "wire/sample", "valves/measured", "state/estimate", "sim/truth"):
        row = messages[f"softfuse/trunk/{key}"]
        assert row["sent"] > 1000 and row["dropped"] == 0, (key, row)


def test_distributed_closed_loop_tracks_like_the_offline_one(tmp_path):
    """lqg_fast for 20 s: the LQG on the REKF's estimate, each a process, through the valves'
    safety logic and emulated DAC; tracking within 25 % of softfuse eval's (issue's target)."""
    out, scenario = _sim_json(tmp_path, "lqg_fast")
    distributed = out["tracking_rmse_deg"]
    offline = evaluate(scenario, ["rekf"]).tracking_rmse_deg
    print(f"\nlqg_fast, 20 s: tracking distributed {distributed:.3f} deg, offline "
          f"{offline:.3f} deg; latency {out['latency_ms']}")
    assert abs(distributed - offline) <= 0.25 * offline, out["latency_ms"]
    for key in ("control/reference", "valves/command", "sim/regulators", "state/estimate"):
        row = out["messages"][f"softfuse/trunk/{key}"]
        assert row["sent"] > 1000 and row["dropped"] == 0, (key, row)
    assert {"estimate_p50", "estimate_p99", "command_p50", "command_p99",
            "estimate_beyond_lag_p99"} <= set(out["latency_ms"])
