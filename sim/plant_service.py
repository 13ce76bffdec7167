"""The plant process: integrates the simulated joint in real time and publishes ``sim/truth``.

Until the devices issue adds the emulated DAC, the regulator set points come from the
open-loop pressure waveform in its parameters (p3 bends; p1 = p2 = 0).
"""

from __future__ import annotations

import time
from typing import Literal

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
        waveform: Literal["sine", "square"] = "sine"
        amplitude_psi: float = 25.0
        frequency_hz: float = 0.05
        rest_s: float = 3.0
        stiffness_scale: float = 1.0
        damping_scale: float = 1.0
        alpha_scale: float = 1.0
        inflate_tau_s: float = 0.08
        deflate_tau_s: float = 0.35

    def __init__(self, node, params: Params) -> None:  # noqa: ANN001
        super().__init__(node, params)
        joint = NOMINAL.scaled(
            stiffness=params.stiffness_scale,
            damping=params.damping_scale,
            alpha=params.alpha_scale,
        )
        lag = PneumaticLag(inflate_tau_s=params.inflate_tau_s, deflate_tau_s=params.deflate_tau_s)
        self.plant = Plant(joint, lag)
        self.truth = node.publisher(keys.SIM_TRUTH, SimTruth)

    def run(self) -> None:
        p = self.params
        start = time.monotonic()
        for _ in self.node.every(p.rate_hz):
            t_s = time.monotonic() - start
            p3 = pressure_waveform_pa(
                t_s, p.waveform, p.amplitude_psi * PSI_TO_PA, p.frequency_hz, p.rest_s
            )
            self.plant.advance(max(t_s - self.plant.t_s, 0.0), (0.0, 0.0, p3))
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
