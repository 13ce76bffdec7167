"""A stiff identified joint runs everywhere (issue 16 item 4): the plant's RK4 sub-steps where
the joint's fastest pole asks for it, and ``softfuse sim --joint`` / ``softfuse eval --joint``
make a parameter file's joint the simulated robot (scaled by the scenario's truth) and the
fusion's and lqg's model.

The joint is what ``softfuse sysid`` returned on a real arm: K = 354 N m/rad, D = 275 N m s/rad,
alpha = 3.65e-4 N m/Pa (724, 319 and 289 x table B.1), a pole near -1.07e4 1/s.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import subprocess
import sys

import msgspec
import numpy as np
import pytest

from analysis.evaluation import evaluate
from conftest import free_port
from model.chamber_lag import PneumaticLag
from model.dynamics import dynamics
from model.parameters import NOMINAL, PSI_TO_PA, JointParameters
from orchestration.catalog import SERVICES
from orchestration.cli import main
from orchestration.hosts import default_hosts_text, host_processes, host_spec, load_deployment
from orchestration.sim_command import scenarios_with_joint, simulated_host
from schemas.config_files import ConfigError, toml_text
from services.runtime.config import load_params, parse_assignment
from services.runtime.service import argument_parser, config_from_args
from sim.emulation import EmulationSettings
from sim.plant import Plant, substeps_for
from sim.scenario import joint_from_file, load_scenarios, scenario_named

STIFF = JointParameters(stiffness_nm_per_rad=354.0, damping_nms_per_rad=275.0,
                        alpha_nm_per_pa=3.65e-4)


@pytest.fixture
def stiff_file(tmp_path):
    """The joint as ``softfuse sysid -o`` writes it: [params.joint]."""
    path = tmp_path / "stiff.toml"
    path.write_text(toml_text({"params": {"joint": msgspec.to_builtins(STIFF)}}, "sysid fit"))
    return path


def test_table_b1_and_the_scenarios_scalings_take_one_rk4_step_a_millisecond():
    assert Plant(NOMINAL, PneumaticLag()).substep_s == 1e-3  # the very same integration
    for scenario in load_scenarios().values():
        assert substeps_for(scenario.true_joint(), 1e-3) == 1, scenario.name
    # the stiff joint's pole -1.08e4 1/s: h |lambda| = 10.8 at 1 ms, <= 2.5 at 1/5 ms
    assert substeps_for(STIFF, 1e-3) == 5


@pytest.mark.parametrize("joint", [
    STIFF,
    # with an identified allocation and a rest angle (eq 3.3's row and eq 3.1's spring)
    msgspec.structs.replace(STIFF, in_plane_row=(-0.52, -0.37, 1.0), rest_angle_rad=0.05),
], ids=["stiff", "stiff-allocated"])
def test_the_stiff_joint_integrates_as_a_stiff_solver_does(joint):
    """RK4 in 0.2 ms sub-steps against Radau (an implicit, L-stable method) on eq 3.9 as
    model.dynamics writes it, the chambers held: the old 1 ms RK4 gave NaN here."""
    import scipy.integrate

    u = (3 * PSI_TO_PA, 8 * PSI_TO_PA, 25 * PSI_TO_PA)
    plant = Plant(joint, PneumaticLag())
    plant.pressure_pa = u
    plant.advance(2.0, u)
    sol = scipy.integrate.solve_ivp(lambda _t, y: dynamics((y[0], y[1]), u, joint), (0, 2),
                                    [0.0, 0.0], method="Radau", rtol=1e-10, atol=1e-12)
    assert plant.x[0] == pytest.approx(sol.y[0, -1], abs=1e-8)
    assert plant.x[1] == pytest.approx(sol.y[1, -1], abs=1e-8)
    assert plant.t_s == pytest.approx(2.0)


def test_the_chambers_follow_the_lag_law_through_the_sub_steps():
    """model.chamber_lag's exact first-order step, whatever the plant's sub-step."""
    lag = PneumaticLag(inflate_tau_s=0.08, deflate_tau_s=0.35)
    command = (1e5, 0.0, 1.5e5)
    plant = Plant(STIFF, lag)
    plant.pressure_pa = (0.0, 8e4, 0.0)  # p1, p3 fill; p2 empties
    plant.advance(0.3, command)
    expected = lag.advance((0.0, 8e4, 0.0), command, 0.3)
    assert plant.pressure_pa == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize(("text", "field"), [
    ("[params.joint]\nstiffness_nm_per_rad = \"stiff\"\n", "params.joint.stiffness_nm_per_rad"),
    ("[params.joint]\nmass_kg = -0.35\n", "params.joint.mass_kg"),
    ("[params.joint]\nalpha_nm_per_pa = nan\n", "params.joint.alpha_nm_per_pa"),
    ("[params.joint]\nstiffnes_nm_per_rad = 1.0\n", "params.joint.stiffnes_nm_per_rad"),
    ("[params]\nestimator = \"rekf\"\n", "params.joint"),
    ("[params.joint\n", "<file>"),
])
def test_a_bad_joint_file_is_named_with_its_field(tmp_path, text, field):
    path = tmp_path / "joint.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        joint_from_file(path)
    assert info.value.source == str(path)
    assert info.value.field == field


def test_a_joint_file_keeps_table_b1_for_what_it_leaves_out(tmp_path):
    path = tmp_path / "joint.toml"
    path.write_text("[params.joint]\nstiffness_nm_per_rad = 354.0\n")
    assert joint_from_file(path) == msgspec.structs.replace(NOMINAL, stiffness_nm_per_rad=354.0)


def test_eval_with_the_stiff_joint_is_stable_and_estimates_it(tmp_path):
    """sine25 with the truth equal to the given joint (the scenario's scales set to 1): the
    REKF within 0.5 deg. Before the sub-steps the plant went to NaN."""
    scenario = msgspec.structs.replace(
        scenario_named("sine25"), joint=STIFF,
        truth=msgspec.structs.replace(scenario_named("sine25").truth, stiffness_scale=1.0,
                                      damping_scale=1.0, alpha_scale=1.0))
    result = evaluate(scenario, ["rekf"])
    print(f"\nsine25, truth = the stiff joint: REKF RMSE {result.rmse_deg['rekf']:.3f} deg")
    assert result.diverged == []
    assert result.rmse_deg["rekf"] <= 0.5


def test_softfuse_eval_joint_runs_sine25_on_the_stiff_joint(stiff_file, capsys):
    """``softfuse eval sine25 --joint FILE``: the truth is the joint scaled by sine25's truth
    (K x 1.10, D x 0.85, alpha x 0.95), the fusion's model the joint itself: no divergence."""
    assert main(["eval", "sine25", "--joint", str(stiff_file), "--estimator", "rekf",
                 "--json", "--jobs", "1"]) == 0
    row = json.loads(capsys.readouterr().out)["scenarios"][0]
    rmse = row["rmse_deg"]["rekf"]
    print(f"\nsoftfuse eval sine25 --joint stiff: REKF RMSE {rmse:.3f} deg")
    assert row["diverged"] == []
    assert math.isfinite(rmse) and rmse < 10.0
    # not the table-B.1 robot: that one's REKF error is 0.13 deg on sine25, the gyro's too
    assert rmse != pytest.approx(evaluate(scenario_named("sine25"), ["rekf"]).rmse_deg["rekf"],
                                 rel=0.05)


def test_the_rekf_is_within_half_a_degree_with_the_scenarios_model_error(stiff_file):
    """sine25's 10 % model error on the stiff identified joint: with the fixed process noise
    tuned on table B.1 the REKF was 0.79 deg off; the noise matched to its rate innovations
    (services.fusion.noise_adaptation) finds how wrong the model is."""
    scenario = msgspec.structs.replace(scenario_named("sine25"), joint=STIFF)
    assert evaluate(scenario, ["rekf"]).rmse_deg["rekf"] <= 0.5


def test_softfuse_eval_names_a_bad_joint_file(tmp_path, capsys):
    path = tmp_path / "joint.toml"
    path.write_text("[params.joint]\ndamping_nms_per_rad = -1.0\n")
    assert main(["eval", "sine25", "--joint", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: params.joint.damping_nms_per_rad:" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def _service_params(argv: list[str], service: str):  # noqa: ANN202
    """What a process of the simulated host reads from its argv, as it reads it: the emulation
    settings and the service's validated [params]."""
    head = argparse.ArgumentParser()
    head.add_argument("name")
    head.add_argument("--emulate", action="append", default=[])
    args, rest = head.parse_known_args(argv[3:])  # after python -m sim.emulated_host
    emulation = msgspec.convert(dict(parse_assignment(t) for t in args.emulate),
                                EmulationSettings)
    module = importlib.import_module(SERVICES[service])
    cls = next(v for v in vars(module).values()
               if isinstance(v, type) and getattr(v, "NAME", None) == service)
    config = config_from_args(argument_parser(cls).parse_args(rest))
    return emulation, load_params(config, cls.Params, "<argv>")


def test_every_process_of_the_simulated_host_gets_the_joint(stiff_file, tmp_path):
    """The fusion and the lqg take the joint as their model; the plant and the emulated
    sensors (which read the scenario from a file) the joint scaled by the scenario's truth."""
    joint = joint_from_file(stiff_file)
    derived = scenarios_with_joint(None, joint, tmp_path)
    scenario = scenario_named("sine25", derived)
    deployment, source = load_deployment(None)
    spec = simulated_host(deployment, host_spec(deployment, "sim", source), scenario,
                          str(derived), None, 0.0)
    argv = dict(host_processes(deployment, "sim", spec))
    _, fusion = _service_params(argv["fusion"], "fusion")
    assert fusion.joint == joint
    _, lqg = _service_params(argv["lqg"], "lqg")
    assert lqg.joint == joint
    emulation, plant = _service_params(argv["plant"], "plant")
    for name, file in (("plant", plant.scenarios_file), ("emulation", emulation.scenarios_file)):
        assert scenario_named(emulation.scenario, file).true_joint() == joint.scaled(
            stiffness=1.10, damping=0.85, alpha=0.95), name
    # without --joint nothing changes: the services keep their table-B.1 default
    plain = simulated_host(deployment, host_spec(deployment, "sim", source),
                           scenario_named("sine25"), None, None, 0.0)
    assert "joint" not in plain.params["fusion"] and "joint" not in plain.params["lqg"]


def test_softfuse_sim_runs_the_stiff_joint(stiff_file, tmp_path):
    """A short ``softfuse sim --joint FILE``: every service a process, the plant integrating
    the stiff joint in real time; the REKF follows it."""
    hosts = tmp_path / "hosts.toml"
    hosts.write_text(default_hosts_text(free_port()))
    run = subprocess.run(
        [sys.executable, "-m", "orchestration.cli", "sim", "--joint", str(stiff_file),
         "--hosts", str(hosts), "--duration", "5", "--json"],
        capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    rmse = out["rmse_deg"]["rekf"]
    print(f"\nsoftfuse sim --joint stiff, 5 s: REKF RMSE {rmse:.3f} deg")
    assert np.isfinite(rmse) and rmse <= 0.5
    assert out["messages"]["softfuse/trunk/sim/truth"]["sent"] > 300
    assert out["restarts"] == {}
