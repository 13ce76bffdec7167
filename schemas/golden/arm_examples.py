"""One canonical, realistic example of each message type of an arm of N segments.

The companions of ``schemas.examples.EXAMPLES`` for ``SegmentWires``, ``ChainEstimate``,
``ChainReference`` and ``SimChainTruth``: their golden vectors (``SegmentWires.msgpack``, ...)
are these examples encoded (``python -m schemas.golden.regenerate`` writes both sets). The
chain estimate is arm3's (three segments); each segment's bend and direction are the norm and
atan2 of its (Dx, Dy), one direction on the (-pi, pi] interval's closed end.
"""

from __future__ import annotations

from schemas.examples import T0_NS
from schemas.messages import (
    ChainEstimate,
    ChainReference,
    Message,
    SegmentEstimate,
    SegmentTruth,
    SegmentWires,
    SimChainTruth,
)

#: the key the SegmentWires example belongs on (its ``segment`` is 2)
SEGMENT_WIRES_KEY = "segment/2/wire"

ARM_EXAMPLES: dict[type[Message], Message] = {
    SegmentWires: SegmentWires(
        t_ns=T0_NS,
        seq=12,
        segment=2,
        lengths_m=(0.2025, 0.19375, 0.205),
        raw_codes=(1_234_567_890, -42, 987_654_321),
    ),
    ChainEstimate: ChainEstimate(
        t_ns=T0_NS,
        seq=21,
        estimator="chain_ekf",
        segments=[
            SegmentEstimate(
                bend_x_rad=0.3,
                bend_y_rad=0.4,
                rate_x_rps=0.0625,
                rate_y_rps=-0.125,
                covariance_rad2=(1.0e-5, 2.5e-6, 2.5e-6, 4.0e-5),
                bend_rad=0.5,
                bend_sigma_rad=0.005,
                direction_rad=0.9272952180016123,
                direction_sigma_rad=0.0125,
                mount_yaw_rad=0.0078125,
            ),
            SegmentEstimate(
                bend_x_rad=-0.125,
                bend_y_rad=0.0,
                rate_x_rps=0.25,
                rate_y_rps=0.0,
                covariance_rad2=(2.0e-5, 0.0, 0.0, 2.0e-5),
                bend_rad=0.125,
                bend_sigma_rad=0.0045,
                direction_rad=3.141592653589793,
                direction_sigma_rad=0.036,
                mount_yaw_rad=-0.015625,
            ),
            SegmentEstimate(
                bend_x_rad=0.0,
                bend_y_rad=-0.25,
                rate_x_rps=-0.03125,
                rate_y_rps=0.5,
                covariance_rad2=(3.0e-5, -1.0e-6, -1.0e-6, 6.0e-5),
                bend_rad=0.25,
                bend_sigma_rad=0.0078,
                direction_rad=-1.5707963267948966,
                direction_sigma_rad=0.022,
                mount_yaw_rad=0.5,
            ),
        ],
        tip_position_m=(0.0425, -0.03125, 0.5875),
        calibrated=True,
        t_newest_sample_ns=T0_NS + 4_000_000,
        t_published_ns=T0_NS + 5_500_000,
    ),
    SimChainTruth: SimChainTruth(
        t_ns=T0_NS,
        seq=33,
        segments=[
            SegmentTruth(bend_x_rad=0.3, bend_y_rad=0.4, rate_x_rps=0.0625, rate_y_rps=-0.125,
                         accel_x_rps2=0.5, accel_y_rps2=-0.25,
                         pressure_pa=(120000.0, 0.0, 48000.5)),
            SegmentTruth(bend_x_rad=-0.125, bend_y_rad=0.0, rate_x_rps=0.25, rate_y_rps=0.0,
                         accel_x_rps2=0.0, accel_y_rps2=1.5, pressure_pa=(0.0, 96500.25, 0.0)),
        ],
        tip_position_m=(0.0375, -0.015625, 0.390625),
    ),
    ChainReference: ChainReference(
        t_ns=T0_NS,
        seq=44,
        tip_position_m=(0.05, 0.0, 0.5625),
        tip_velocity_mps=(0.0, 0.03125, -0.0078125),
    ),
}
