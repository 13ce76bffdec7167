"""Every message on softfuse's Zenoh keys, one msgspec Struct per message type.

Each field's name ends with its SI unit; a one-line comment says what it is. All messages carry
``v`` (schema version of that message type), ``t_ns`` (acquisition time, nanoseconds since the
Unix epoch, ``CLOCK_REALTIME`` of the producing host) and ``seq`` (counter per publisher, so
loss is visible).

Structs are in map form: the bytes are exactly ``msgpack.packb`` of the same dict, so any
MessagePack library in any language reads them. Every float must be finite unless the class
lists the field in ``NONFINITE_OK``; the check runs in ``__post_init__``, which msgspec calls on
construction and on decoding alike, so an invalid message can neither be built nor received.

Compatibility policy (see also README "Message contract"):

* adding a field **with a default** is compatible: old readers ignore it, new readers fill
  the default when it is absent. ``v`` stays.
* renaming, removing or retyping a field, changing its unit, or adding a required field is
  incompatible: bump ``VERSION`` (and the ``v`` default) of that class. A receiver rejects a
  message whose ``v`` differs from its own ``VERSION`` with a ``SchemaError``.
* a new enum value is incompatible for readers that do not know it (they reject it), so it
  also bumps ``v``.
"""

from __future__ import annotations

import enum
import math
from typing import Annotated, ClassVar

import msgspec

UInt = Annotated[int, msgspec.Meta(ge=0)]
Byte = Annotated[int, msgspec.Meta(ge=0, le=255)]
Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]
Name = Annotated[str, msgspec.Meta(min_length=1, max_length=64)]

#: the most segments an arm has; segments are numbered 1..MAX_SEGMENTS from the base
MAX_SEGMENTS = 4
SegmentIndex = Annotated[int, msgspec.Meta(ge=1, le=MAX_SEGMENTS)]


class Message(msgspec.Struct, kw_only=True):
    """Base of every softfuse message: version, acquisition time and sequence number."""

    VERSION: ClassVar[int] = 1
    NONFINITE_OK: ClassVar[frozenset[str]] = frozenset()

    v: int = 1  # schema version of this message type; must equal the class's VERSION
    t_ns: UInt  # [ns] acquisition time since the Unix epoch, producing host's CLOCK_REALTIME
    seq: UInt = 0  # per-publisher counter, set by the publisher helper

    def __post_init__(self) -> None:
        if self.v != self.VERSION:
            raise ValueError(
                f"unsupported schema version v={self.v} (this reader speaks v={self.VERSION})"
                " - at `$.v`"
            )
        _require_finite(self, self.NONFINITE_OK)


def _require_finite(struct: msgspec.Struct, skip: frozenset[str] = frozenset()) -> None:
    """Raise ValueError naming the field path (msgspec's `` - at `$...` `` form) of the first
    non-finite float of ``struct``'s float fields (scalars, tuples, dict values) not in ``skip``."""
    for name in _float_fields(type(struct)):
        if name in skip:
            continue
        value = getattr(struct, name)
        if isinstance(value, float):
            if not math.isfinite(value):
                raise ValueError(f"must be finite, got {value!r} - at `$.{name}`")
        elif isinstance(value, tuple):
            for i, item in enumerate(value):
                if not math.isfinite(item):
                    raise ValueError(f"must be finite, got {item!r} - at `$.{name}[{i}]`")
        elif isinstance(value, dict):
            for k, item in value.items():
                if not math.isfinite(item):
                    raise ValueError(f"must be finite, got {item!r} - at `$.{name}.{k}`")


_FLOAT_FIELDS: dict[type, tuple[str, ...]] = {}


def _float_fields(cls: type) -> tuple[str, ...]:
    """Names of the fields of ``cls`` holding floats (scalars, tuples or dict values)."""
    cached = _FLOAT_FIELDS.get(cls)
    if cached is None:
        names = []
        for field in msgspec.structs.fields(cls):
            info = msgspec.inspect.type_info(field.type)
            if _holds_float(info):
                names.append(field.name)
        cached = _FLOAT_FIELDS[cls] = tuple(names)
    return cached


def _holds_float(info: msgspec.inspect.Type) -> bool:
    if isinstance(info, msgspec.inspect.FloatType):
        return True
    if isinstance(info, msgspec.inspect.TupleType):
        return any(isinstance(t, msgspec.inspect.FloatType) for t in info.item_types)
    if isinstance(info, msgspec.inspect.DictType):
        return isinstance(info.value_type, msgspec.inspect.FloatType)
    return False


# --------------------------------------------------------------------------------------------
# enumerations


class EstimatorName(enum.StrEnum):
    """Which estimator produced a ``StateEstimate``."""

    REKF = "rekf"
    EKF = "ekf"
    UKF = "ukf"
    KF = "kf"
    KINEMATIC = "kinematic"


class SensorStatus(enum.StrEnum):
    """What the fusion did with one measurement row at one tick."""

    FUSED = "fused"  # in the update
    REJECTED = "rejected"  # present but failed the NIS gate or was not finite
    ABSENT = "absent"  # no sample bracketed the estimation time within max_gap


class ReferenceMode(enum.StrEnum):
    """What a ``Reference`` prescribes."""

    ANGLE = "angle"  # closed loop: track theta_ref_rad
    PRESSURE = "pressure"  # open loop: apply pressure_ref_pa


class ValveState(enum.StrEnum):
    """The valve service's safety state."""

    ARMED = "armed"  # commands pass (clamped and rate limited)
    VENTED = "vented"  # outputs at zero (watchdog, shutdown or error); re-arms on valid commands
    ESTOP = "estop"  # outputs at zero until an explicit re-arm


class EStopAction(enum.StrEnum):
    """What an operator asks of the valves."""

    ENGAGE = "engage"  # vent now and stay vented
    REARM = "rearm"  # leave the estop state (to vented, then armed by valid commands)


# --------------------------------------------------------------------------------------------
# sensors


class ImuRaw(Message, kw_only=True):
    """One BNO055 sample, in the IMU's own axes (key ``imu/{device}/raw``).

    A single joint (N = 1) has the devices "base" and "tip"; an arm of N segments has "base"
    and "end1" ... "endN" (the IMU at the end of segment j, counted from the base). The ImuRaw
    messages of one reading round of all the arm's IMUs carry the same ``t_ns``: the chain
    fusion groups them by it.
    """

    device: Name  # which IMU: "base" or "tip" (N = 1); "base", "end1" ... "endN" (an arm)
    accel_mps2: Vec3  # [m/s^2] specific force x, y, z (gravity plus linear acceleration)
    gyro_rps: Vec3  # [rad/s] angular rate x, y, z
    calib_status: Byte = 0  # CALIB_STAT register: sys[7:6] gyro[5:4] accel[3:2] mag[1:0]


class ImuAngles(Message, kw_only=True):
    """Bending angle from the two IMUs (key ``imu/angles``), eq 3.5-3.7."""

    theta_accel_rad: float  # [rad] tip minus base accelerometer tilt about the bending axis
    theta_gyro_rad: float  # [rad] integrated relative gyro rate (tip minus base)
    omega_gyro_rps: float  # [rad/s] relative gyro rate about the bending axis (tip minus base)
    accel_norm_base_mps2: float  # [m/s^2] |a| of the base IMU (near g when it only feels gravity)
    accel_norm_tip_mps2: float  # [m/s^2] |a| of the tip IMU


class WireSample(Message, kw_only=True):
    """Both draw-wire sensors (key ``wire/sample``), eq 3.8."""

    l1_m: float  # [m] extracted length of wire 1
    l2_m: float  # [m] extracted length of wire 2
    theta_wire_rad: float  # [rad] (L1 - L2) / (2 d_r), eq 3.8
    raw_codes: tuple[int, int]  # ADS1263 32-bit two's-complement codes of wire 1 and wire 2


class SegmentWires(Message, kw_only=True):
    """The three draw wires of one segment of an arm (key ``segment/{j}/wire``).

    ``segment`` repeats the key's j; a message whose ``segment`` differs from its key's j is
    malformed (``schemas.keys.key_disagreement`` names both).
    """

    segment: SegmentIndex  # j, the segment counted from the base, 1..MAX_SEGMENTS
    lengths_m: Vec3  # [m] extracted lengths of the wires at chambers 1, 2, 3
    raw_codes: tuple[int, int, int]  # ADS1263 32-bit two's-complement codes of wires 1, 2, 3


class MocapPose(Message, kw_only=True):
    """One rigid body from motion capture (key ``mocap/{body}/pose``), NatNet frame."""

    body: Name  # rigid body name: "base" or "tip"
    frame: UInt  # NatNet frame number
    position_m: Vec3  # [m] position x, y, z in the mocap frame
    orientation_xyzw: Vec4  # [1] unit quaternion qx, qy, qz, qw in the mocap frame
    marker_error_m: float  # [m] mean marker residual
    tracking_valid: bool  # NatNet params bit 0


class MocapAngle(Message, kw_only=True):
    """Ground-truth bending angle from motion capture (key ``mocap/angle``); never fused."""

    frame: UInt  # NatNet frame number
    theta_rad: float  # [rad] rotation of tip relative to base about the bending axis
    tracking_valid: bool  # both bodies tracked in this frame


# --------------------------------------------------------------------------------------------
# estimation and control


class SensorReport(msgspec.Struct, kw_only=True):
    """Diagnostics of one measurement row at one fusion tick (PX4's estimator innovations)."""

    name: Name  # measurement row: "accel", "gyro", "gyro_rate", "wire", ...
    status: SensorStatus  # fused, rejected or absent
    innovation: float  # [rad] or [rad/s] (rate rows): z - h(x_prior)
    innovation_var: float  # [rad^2] or [rad^2/s^2]: H P H^T + R of that row
    nis: float  # [1] normalised innovation squared, innovation^2 / innovation_var

    def __post_init__(self) -> None:
        for name in ("innovation", "innovation_var", "nis"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"must be finite, got {value!r} - at `$.{name}`")


class StateEstimate(Message, kw_only=True):
    """The fused state at time t_ns (key ``state/estimate``)."""

    estimator: EstimatorName  # which filter produced it
    theta_rad: float  # [rad] bending angle q (x1)
    omega_rps: float  # [rad/s] bending rate q-dot (x2)
    covariance: Vec4  # P row-major: [rad^2, rad^2/s, rad^2/s, rad^2/s^2]
    t_newest_sample_ns: UInt  # [ns] acquisition time of the newest sample this estimate used
    sensors: list[SensorReport] = []  # per measurement row: innovation, variance, NIS, status
    t_published_ns: UInt = 0  # [ns] when the fusion service published it (0: not stamped)


class SegmentEstimate(msgspec.Struct, kw_only=True):
    """One segment of a ``ChainEstimate``, in Della Santina et al. (2020)'s bending components.

    (Dx, Dy) is the segment's bending vector: its norm is the bend angle, its direction the
    bending direction; both components are smooth through the straight pose, where the
    direction alone is undefined (hence its sigma, capped at pi).
    """

    bend_x_rad: float  # [rad] bending component Dx
    bend_y_rad: float  # [rad] bending component Dy
    rate_x_rps: float  # [rad/s] rate of Dx
    rate_y_rps: float  # [rad/s] rate of Dy
    covariance_rad2: Vec4  # [rad^2] covariance of (Dx, Dy), 2x2 row-major
    bend_rad: float  # [rad] bend angle |(Dx, Dy)|
    bend_sigma_rad: float  # [rad] standard deviation of the bend angle
    direction_rad: float  # [rad] bending direction atan2(Dy, Dx), in (-pi, pi]
    direction_sigma_rad: float  # [rad] standard deviation of the direction, capped at pi
    mount_yaw_rad: float  # [rad] the segment's end IMU's estimated mount yaw

    def __post_init__(self) -> None:
        _require_finite(self)


#: a chain's segments, base first: 1..MAX_SEGMENTS of them
SegmentEstimates = Annotated[
    list[SegmentEstimate], msgspec.Meta(min_length=1, max_length=MAX_SEGMENTS)
]


class ChainEstimate(Message, kw_only=True):
    """The fused state of an arm of N = 1..MAX_SEGMENTS segments at t_ns (key
    ``chain/estimate``)."""

    estimator: Name  # which filter produced it, e.g. "chain_ekf"
    segments: SegmentEstimates  # one per segment, base first (1..MAX_SEGMENTS of them)
    tip_position_m: Vec3  # [m] the arm's tip x, y, z in the base frame
    calibrated: bool  # the rest calibration is done (before it, the model's prediction alone)
    t_newest_sample_ns: UInt  # [ns] acquisition time of the newest sample this estimate used
    t_published_ns: UInt = 0  # [ns] when the fusion service published it (0: not stamped)


class Reference(Message, kw_only=True):
    """What the controller is asked to do (key ``control/reference``)."""

    mode: ReferenceMode  # angle tracking (closed loop) or pressure waveform (open loop)
    theta_ref_rad: float = 0.0  # [rad] reference angle (mode angle)
    omega_ref_rps: float = 0.0  # [rad/s] reference rate (mode angle)
    pressure_ref_pa: Vec3 = (0.0, 0.0, 0.0)  # [Pa] chamber pressures p1, p2, p3 (mode pressure)


class PressureCommand(Message, kw_only=True):
    """Regulator set points: asked for (``valves/command``, from lqg), written to the DAC by
    the valves after their safety logic (``valves/applied``, ``t_ns`` = when written), or what
    the emulated DAC tells the simulated regulators (``sim/regulators``, ``t_source_ns`` = 0).
    An arm's segment j uses ``segment/{j}/valves/command`` and ``segment/{j}/valves/applied``."""

    pressure_pa: Vec3  # [Pa] gauge set points of chambers p1, p2, p3
    t_source_ns: UInt  # [ns] acquisition time of the newest sensor sample behind this command


class PressureMeasured(Message, kw_only=True):
    """Regulator monitor outputs, the filter's input u (key ``valves/measured``; an arm's
    segment j: ``segment/{j}/valves/measured``)."""

    pressure_pa: Vec3  # [Pa] gauge pressures of chambers p1, p2, p3 read from the monitors


class ValveStatus(Message, kw_only=True):
    """The valve service's state, on every change and at 1 Hz (key ``valves/status``; an arm's
    segment j: ``segment/{j}/valves/status``)."""

    state: ValveState  # armed, vented or estop
    reason: str  # why it is in this state ("watchdog", "estop by alice", ...)
    output_pa: Vec3  # [Pa] what the DAC was last told, p1, p2, p3
    p_max_pa: float  # [Pa] the clamp in force
    t_written_ns: UInt  # [ns] when the DAC was last written
    t_source_ns: UInt  # [ns] t_source_ns of the command last written (0: none)


class EStop(Message, kw_only=True):
    """An operator's emergency stop or re-arm (key ``valves/estop``; an arm's segment j:
    ``segment/{j}/valves/estop``)."""

    action: EStopAction  # engage or rearm
    operator: Name  # who asked
    reason: str = ""  # free text


# --------------------------------------------------------------------------------------------
# operation


class Health(Message, kw_only=True):
    """A service's vital signs, published at 1 Hz (key ``health/{service}``)."""

    service: Name  # service name
    host: str  # host name
    pid: UInt  # process id
    uptime_s: float  # [s] since the service started
    published: dict[str, UInt] = {}  # messages published, per key
    received: dict[str, UInt] = {}  # valid messages received, per key
    rate_hz: dict[str, float] = {}  # [Hz] receive or publish rate over the last period, per key
    dropped: dict[str, UInt] = {}  # messages lost (sequence gaps), per key
    decode_errors: dict[str, UInt] = {}  # bytes that did not decode to a valid message, per key
    last_error: str = ""  # the most recent error, one line
    overruns: UInt = 0  # fixed-rate loop ticks that ran late
    #: the service's own counts of what went wrong or was worked around, by name (e.g. the imu
    #: service's ``read_errors``, the fusion's ``late.imu``, ``missing_input``, ``reacquired``)
    counters: dict[str, UInt] = {}


class SimTruth(Message, kw_only=True):
    """The simulated plant's true state (key ``sim/truth``); simulation only, never fused."""

    theta_rad: float  # [rad] true bending angle q
    omega_rps: float  # [rad/s] true bending rate q-dot
    alpha_rps2: float  # [rad/s^2] true bending acceleration q-ddot
    pressure_pa: Vec3  # [Pa] true chamber pressures p1, p2, p3 (after the pneumatic lag)
    command_pa: Vec3  # [Pa] regulator set points p1, p2, p3 the plant is following


class ChainReferenceMode(enum.StrEnum):
    """What a ``ChainReference`` prescribes."""

    TIP = "tip"  # the tip's position (the controller's inverse kinematics finds the bends)
    BENDS = "bends"  # every segment's bend, directly


class SegmentReference(msgspec.Struct, kw_only=True):
    """One segment of a ``ChainReference`` in mode bends: its bending components and rates."""

    bend_x_rad: float  # [rad] reference bending component Dx
    bend_y_rad: float  # [rad] reference bending component Dy
    rate_x_rps: float = 0.0  # [rad/s] its rate (the controller's feedforward)
    rate_y_rps: float = 0.0  # [rad/s]

    def __post_init__(self) -> None:
        _require_finite(self)


#: a chain reference's segments, base first: 0 (mode tip) to MAX_SEGMENTS of them
SegmentReferences = Annotated[list[SegmentReference], msgspec.Meta(max_length=MAX_SEGMENTS)]


class ChainReference(Message, kw_only=True):
    """What an arm is asked to do (key ``chain/reference``), in the base frame: its tip's
    position (mode tip) or every segment's bend (mode bends: ``segments``, one per segment
    from the base). ``mode`` and ``segments`` were added with defaults: a reference from
    before them is a tip reference."""

    tip_position_m: Vec3 = (0.0, 0.0, 0.0)  # [m] the tip reference x, y, z (mode tip)
    tip_velocity_mps: Vec3 = (0.0, 0.0, 0.0)  # [m/s] its rate of change (feedforward)
    mode: ChainReferenceMode = ChainReferenceMode.TIP
    segments: SegmentReferences = []  # mode bends: one per segment, from the base (the
    #: controller drops a bends reference of another number of segments than its arm's)


class SegmentTruth(msgspec.Struct, kw_only=True):
    """One segment of a ``SimChainTruth``: its true bending components and their first two
    derivatives (what an emulated IMU at its end reads: sim.rigs.chain_imu), and its chambers'
    true pressures (what the regulators' monitor outputs follow: sim.rigs.valves)."""

    bend_x_rad: float  # [rad] true bending component Dx
    bend_y_rad: float  # [rad] true bending component Dy
    rate_x_rps: float  # [rad/s] rate of Dx
    rate_y_rps: float  # [rad/s] rate of Dy
    accel_x_rps2: float  # [rad/s^2] second derivative of Dx
    accel_y_rps2: float  # [rad/s^2] second derivative of Dy
    #: [Pa] true chamber pressures p1, p2, p3 (after the pneumatic lag); added with a default
    #: (a truth from before it decodes with zeros)
    pressure_pa: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        _require_finite(self)


#: a simulated arm's segments, base first: 1..MAX_SEGMENTS of them
SegmentTruths = Annotated[
    list[SegmentTruth], msgspec.Meta(min_length=1, max_length=MAX_SEGMENTS)
]


class SimChainTruth(Message, kw_only=True):
    """The simulated arm's true state (key ``sim/chain_truth``); simulation only, never fused."""

    segments: SegmentTruths  # one per segment, base first
    tip_position_m: Vec3  # [m] the true tip x, y, z in the base frame


ALL_MESSAGES: tuple[type[Message], ...] = (
    ImuRaw,
    ImuAngles,
    WireSample,
    MocapPose,
    MocapAngle,
    StateEstimate,
    Reference,
    PressureCommand,
    PressureMeasured,
    ValveStatus,
    EStop,
    Health,
    SimTruth,
    SegmentWires,
    ChainEstimate,
    ChainReference,
    SimChainTruth,
)
