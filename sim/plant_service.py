"""The plant process: integrates the simulated joint in real time and publishes ``sim/truth``.

The regulator set points come from the scenario's open-loop pressure waveform (p3 bends;
p1 = p2 = 0). Taking them from the emulated DAC of the valve service instead is the next step
(the devices issue); until then the valves' commands do not reach the simulated chambers.
"""

from __future__ import annotations

import time

import msgspec

from model.parameters import NOMINAL, PSI_TO_PA
from schemas import SimTruth, keys
from services.runtime import Service, now_ns, run_service
from sim.plant import Plant, PneumaticLag
from sim.waveforms import pressure_waveform_pa


class PlantService(Service):
    """Simulated robot: true dynamics plus pneumatics, published on sim/truth."""

    NAME = "plant"
    DESCRIPTION = "Simulated soft joint: integrates the true plant and publishes sim/truth."

    class Params(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
        rate_hz: float = 100.0  # sim/truth publication rate
        scenario: str = "sine25"  # truth scales, pneumatic lag and pressure waveform
        scenarios_file: str = ""  # "" = the packaged benchmark

    def __init__(self, node, params: Params) -> None:  # noqa: ANN001
        super().__init__(node, params)
        from sim.scenario import scenario_named

        scenario = scenario_named(params.scenario, params.scenarios_file or None)
        if scenario.input != "pressure":
            raise ValueError(f"scenario {scenario.name!r} is closed loop: the controller that "
                             "drives it is not built yet (the control issue)")
        self.scenario = scenario
        t = scenario.truth
        joint = NOMINAL.scaled(stiffness=t.stiffness_scale, damping=t.damping_scale,
                               alpha=t.alpha_scale)
        lag = PneumaticLag(inflate_tau_s=t.inflate_tau_s, deflate_tau_s=t.deflate_tau_s)
        self.plant = Plant(joint, lag)
        self.truth = node.publisher(keys.SIM_TRUTH, SimTruth)

    def run(self) -> None:
        s = self.scenario
        amplitude_pa = min(s.amplitude_psi, s.p_max_psi) * PSI_TO_PA
        start = time.monotonic()

        def command(t_s: float) -> tuple[float, float, float]:
            return (0.0, 0.0, pressure_waveform_pa(t_s, s.waveform, amplitude_pa,
                                                   s.frequency_hz, s.rest_s))

        for _ in self.node.every(self.params.rate_hz):
            t_s = time.monotonic() - start
            self.plant.advance(max(t_s - self.plant.t_s, 0.0), command)
            q, qd = self.plant.x
            self.truth.put(
                SimTruth(
                    t_ns=now_ns(),
                    theta_rad=q,
                    omega_rps=qd,
                    alpha_rps2=self.plant.qdd_rps2,
                    pressure_pa=self.plant.pressure_pa,
                    command_pa=self.plant.command_pa,
                )
            )


def main(argv: list[str] | None = None) -> int:
    return run_service(PlantService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
