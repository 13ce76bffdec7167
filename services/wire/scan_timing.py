"""How long an ADS1263 scan of several inputs takes, and whether it fits a wire service's rate.

Every mux change restarts the ADS1263's conversion, and an input's code is ready only after the
first conversion after it: t(STDR) of the datasheet's conversion-latency table (TI SBAS661C,
Table 9-13; ``drivers.ads1263.first_conversion_latency_s``). A scan of n inputs (one mux
restart each) takes n t(STDR) before the SPI traffic; both wire services (services.wire.service:
the planar robot's two wires; services.wire.chain_service: an arm's 3 N) check at start that it
fits in the period of their rate.
"""

from __future__ import annotations

from drivers.ads1263 import DATA_RATES_SPS, FILTERS, first_conversion_latency_s
from schemas.config_files import ConfigError

#: the filter the wire services configure (the driver's default): its latency decides the scan
FILTER = "sinc1"


def scan_time_s(n_inputs: int, data_rate_sps: float, filter_name: str = FILTER) -> float:
    """The conversions of one scan of ``n_inputs`` [s]: n t(STDR), each mux change restarting
    the conversion (datasheet SBAS661C, Table 9-13; SPI traffic not included)."""
    return n_inputs * first_conversion_latency_s(FILTERS[filter_name],
                                                 DATA_RATES_SPS.index(data_rate_sps))


def check_scan_fits(n_inputs: int, rate_hz: float, data_rate_sps: float, source: str) -> None:
    """A ConfigError on ``rate_hz`` unless a scan of ``n_inputs`` (``scan_time_s``) fits in
    1 / rate_hz; it says the highest rate at ``data_rate_sps`` and the data rate the rate
    needs (a ConfigError on ``data_rate_sps`` when it is none of the ADS1263's rates)."""
    if data_rate_sps not in DATA_RATES_SPS:
        raise ConfigError(source, "data_rate_sps", f"expected one of the ADS1263's data rates "
                          f"{DATA_RATES_SPS} [SPS], got {data_rate_sps!r}")
    needed_s = scan_time_s(n_inputs, data_rate_sps)
    if needed_s <= 1.0 / rate_hz:
        return
    fitting = [dr for dr in DATA_RATES_SPS if scan_time_s(n_inputs, dr) <= 1.0 / rate_hz]
    remedy = (f"data_rate_sps = {fitting[0]:g} or faster fits {rate_hz:g} Hz" if fitting else
              f"no data rate fits {rate_hz:g} Hz (at most "
              f"{1.0 / scan_time_s(n_inputs, DATA_RATES_SPS[-1]):.0f} Hz at "
              f"{DATA_RATES_SPS[-1]:g} SPS)")
    raise ConfigError(source, "rate_hz", f"{rate_hz:g} Hz leaves {1e3 / rate_hz:.2f} ms per "
                      f"scan but {n_inputs} mux restarts at data_rate_sps = {data_rate_sps:g} "
                      f"take {needed_s * 1e3:.2f} ms: at most {1.0 / needed_s:.1f} Hz at this "
                      f"data rate; {remedy}")
