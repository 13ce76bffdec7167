"""The contracts (ground floor): the wire's message types, key expressions and codec, golden
vectors, and the configuration files' reading and validation (``config_files``).

``from schemas import ImuRaw, encode, decode, SchemaError, keys``

May import: msgspec, tomli-w and itself; nothing else of the project.
"""

from schemas import keys
from schemas.codec import SchemaError, decode, decode_as, encode
from schemas.messages import (
    ALL_MESSAGES,
    MAX_SEGMENTS,
    ChainEstimate,
    ChainReference,
    ChainReferenceMode,
    EstimatorName,
    EStop,
    EStopAction,
    Health,
    ImuAngles,
    ImuRaw,
    Message,
    MocapAngle,
    MocapPose,
    PressureCommand,
    PressureMeasured,
    Reference,
    ReferenceMode,
    SegmentEstimate,
    SegmentReference,
    SegmentTruth,
    SegmentWires,
    SensorReport,
    SensorStatus,
    SimChainTruth,
    SimTruth,
    StateEstimate,
    ValveState,
    ValveStatus,
    WireSample,
)

__all__ = [
    "ALL_MESSAGES", "MAX_SEGMENTS", "ChainEstimate", "ChainReference", "ChainReferenceMode",
    "EStop", "EStopAction", "EstimatorName", "Health", "ImuAngles", "ImuRaw", "Message",
    "MocapAngle", "MocapPose", "PressureCommand", "PressureMeasured", "Reference",
    "ReferenceMode", "SchemaError", "SegmentEstimate", "SegmentReference", "SegmentTruth",
    "SegmentWires", "SensorReport", "SensorStatus", "SimChainTruth", "SimTruth",
    "StateEstimate", "ValveState", "ValveStatus", "WireSample", "decode", "decode_as", "encode",
    "keys",
]
