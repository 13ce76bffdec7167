"""The lqg service: control/reference in, valves/command out (thesis 3.6).

The reference comes from whoever publishes control/reference (``reference = "subscribe"``, the
default: on a robot nothing moves until an operator's tool asks), or from a scenario of the
benchmark file (``reference = "scenario"``: this service generates it and publishes it on
control/reference; ``softfuse sim`` runs it so). Per mode:

* ``pressure`` (open loop, thesis 4.2-4.3): the reference's pressures go straight to the valves;
* ``angle`` (closed loop, 4.4): the gain-scheduled LQR of services.lqg.control on the newest
  state/estimate (the REKF's, by the fusion service's default).

Closed loop stops commanding, so the valve service vents on its watchdog, when the estimate is
stale (its newest sample older than ``stale_s``) or its angle's standard deviation exceeds
``max_theta_std_rad``; the reason goes to Health's last_error, and the integral is reset so the
loop resumes cleanly when the estimate returns. Each command carries the acquisition time of the
newest sensor sample behind it (``t_source_ns``), for the end-to-end latency figure.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Literal

import msgspec

from model.parameters import NOMINAL, JointParameters
from schemas import PressureCommand, Reference, ReferenceMode, StateEstimate, keys
from services.lqg.control import Controller, LqgSettings
from services.runtime import Service, now_ns, run_service
from services.runtime.config import ConfigError
from sim.scenario import scenario_named
from sim.waveforms import ScenarioReference

log = logging.getLogger("softfuse")


class LqgParams(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    reference: Literal["scenario", "subscribe"] = "subscribe"
    scenario: str = "lqg_slow"  # with reference = "scenario": which one
    scenarios_file: str = ""
    start_epoch_s: float = 0.0  # the experiment's t = 0 on the wall clock (0: when started)
    control_rate_hz: float = 0.0  # 0: the scenario's control_rate_hz
    stale_s: float = 0.2  # hold commands when the newest sample behind the estimate is older
    max_theta_std_rad: float = 0.05  # hold commands when the estimate is less certain
    lqg: LqgSettings = LqgSettings()
    joint: JointParameters = NOMINAL  # the model the gains are designed on


class LqgService(Service):
    """Reference generator and LQG controller; publishes valves/command."""

    NAME = "lqg"
    DESCRIPTION = "LQG control: state/estimate and control/reference in, valves/command out."
    Params = LqgParams

    def __init__(self, node, params: LqgParams) -> None:  # noqa: ANN001
        super().__init__(node, params)
        source = params.scenarios_file or "scenarios"
        self.scenario = scenario_named(params.scenario, params.scenarios_file or None)
        rate = params.control_rate_hz or self.scenario.control_rate_hz
        if not (math.isfinite(rate) and rate > 0):
            raise ConfigError(source, "control_rate_hz", f"expected > 0, got {rate!r}")
        self.rate_hz = rate
        self.generator = ScenarioReference(self.scenario)
        self.controller = Controller(params.joint, rate, params.lqg)
        self.lock = threading.Lock()
        self.estimate: StateEstimate | None = None
        self.reference: Reference | None = None
        self.holding = ""  # why closed loop is not commanding ("" when it is)
        self.wake = threading.Event()  # a new estimate arrived
        self.command = node.publisher(keys.VALVES_COMMAND, PressureCommand)
        node.subscribe(keys.STATE_ESTIMATE, self._on_estimate)
        if params.reference == "scenario":
            self.reference_pub = node.publisher(keys.CONTROL_REFERENCE, Reference)
        else:
            node.subscribe(keys.CONTROL_REFERENCE, self._on_reference)

    def _on_estimate(self, _key: str, m: StateEstimate) -> None:
        with self.lock:
            self.estimate = m
        self.wake.set()

    def _on_reference(self, _key: str, m: Reference) -> None:
        with self.lock:
            self.reference = m

    def _hold(self, reason: str) -> None:
        if reason != self.holding:
            if reason:
                log.warning("lqg: not commanding: %s", reason)
                self.node.stats.record_error(f"not commanding: {reason}")
            else:
                log.info("lqg: commanding again")
            self.holding = reason
        if reason:
            self.controller.reset()

    def _current_reference(self, t_s: float, t_ns: int) -> Reference | None:
        if self.params.reference == "subscribe":
            with self.lock:
                return self.reference
        mode, theta, omega, pressure = self.generator.at(t_s)
        if self.generator.resting(t_s):
            mode, pressure = ReferenceMode.PRESSURE, (0.0, 0.0, 0.0)
        ref = Reference(t_ns=t_ns, mode=mode, theta_ref_rad=theta, omega_ref_rps=omega,
                        pressure_ref_pa=pressure)
        self.reference_pub.put(ref)
        return ref

    def step(self, t_ns: int, t_s: float, dt_s: float | None = None) -> None:
        """One control step at wall time t_ns (t_s into the experiment), dt_s after the last."""
        ref = self._current_reference(t_s, t_ns)
        if ref is None:
            self._hold("no control/reference yet")
            return
        if ref.mode == ReferenceMode.PRESSURE:
            self._hold("")
            self.controller.reset()
            self.command.put(PressureCommand(t_ns=t_ns, pressure_pa=ref.pressure_ref_pa,
                                             t_source_ns=t_ns))
            return
        with self.lock:
            est = self.estimate
        if est is None:
            self._hold("no state/estimate yet")
            return
        age_s = (t_ns - est.t_newest_sample_ns) * 1e-9
        if age_s > self.params.stale_s:
            self._hold(f"estimate stale: newest sample {age_s:.3f} s old "
                       f"(> stale_s = {self.params.stale_s} s)")
            return
        var = est.covariance[0]
        if not var <= self.params.max_theta_std_rad ** 2:
            self._hold(f"estimate uncertain: sigma(theta) = {math.sqrt(max(var, 0.0)):.4f} rad "
                       f"(> max_theta_std_rad = {self.params.max_theta_std_rad})")
            return
        self._hold("")
        pressure = self.controller.step(est.theta_rad, est.omega_rps, ref.theta_ref_rad,
                                        ref.omega_ref_rps, dt_s)
        self.command.put(PressureCommand(t_ns=now_ns(), pressure_pa=pressure,
                                         t_source_ns=est.t_newest_sample_ns))

    def run(self) -> None:
        """Step on every new estimate (at once: no waiting for a period, for the latency) and
        at least every 1 / control_rate_hz (the open loop, the staleness checks)."""
        start = self.params.start_epoch_s or time.time()
        period_s = 1.0 / self.rate_hz
        last = time.monotonic()
        while not self.node.stop.is_set():
            self.wake.wait(max(last + period_s - time.monotonic(), 0.0))
            self.wake.clear()
            now = time.monotonic()
            t_ns = now_ns()
            self.step(t_ns, t_ns * 1e-9 - start, min(now - last, 2.0 * period_s))
            last = now


def main(argv: list[str] | None = None) -> int:
    return run_service(LqgService, argv)
