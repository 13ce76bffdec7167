"""The open-loop commander: plays a scenario's pressure waveform on valves/command.

The thesis's open-loop experiments (4.2, 4.3): the low-level controller follows a pressure
trajectory while the estimator runs. Commands go out at control_rate_hz, well inside the valve
watchdog, and pass the valve service's safety logic like any other command.
"""

from __future__ import annotations

import time

import msgspec

from model.parameters import PSI_TO_PA
from schemas import PressureCommand, keys
from services.runtime import Service, now_ns, run_service
from sim.scenario import scenario_named
from sim.waveforms import pressure_waveform_pa


class OpenLoopParams(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    scenario: str = "sine25"
    scenarios_file: str = ""
    start_epoch_s: float = 0.0  # the experiment's t = 0 on the wall clock (0: when started)


class OpenLoopService(Service):
    """valves/command = the scenario's open-loop pressure waveform (p3; p1 = p2 = 0)."""

    NAME = "openloop"
    DESCRIPTION = "Plays a scenario's open-loop pressure waveform on valves/command."
    Params = OpenLoopParams

    def __init__(self, node, params: OpenLoopParams) -> None:  # noqa: ANN001
        super().__init__(node, params)
        self.scenario = scenario_named(params.scenario, params.scenarios_file or None)
        if self.scenario.input != "pressure":
            from services.runtime.config import ConfigError

            raise ConfigError(params.scenarios_file or "scenarios", "scenario",
                              f"{self.scenario.name!r} is closed loop: the lqg service drives it")
        self.command = node.publisher(keys.VALVES_COMMAND, PressureCommand)

    def run(self) -> None:
        s = self.scenario
        amplitude_pa = min(s.amplitude_psi, s.p_max_psi) * PSI_TO_PA
        start = self.params.start_epoch_s or time.time()
        for _ in self.node.every(s.control_rate_hz):
            t_s = time.time() - start  # before the start: tau < 0, so zero pressure
            p3 = pressure_waveform_pa(t_s, s.waveform, amplitude_pa, s.frequency_hz, s.rest_s)
            t_ns = now_ns()
            self.command.put(PressureCommand(t_ns=t_ns, pressure_pa=(0.0, 0.0, p3),
                                             t_source_ns=t_ns))


def main(argv: list[str] | None = None) -> int:
    return run_service(OpenLoopService, argv)
