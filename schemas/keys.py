"""Key expressions: ``softfuse/{robot}/...`` builders and the registry key -> message type.

Relative keys (everything after ``softfuse/{robot}/``) are what services name; ``full_key``
adds the prefix. ``*`` in a registry pattern stands for exactly one key segment; in the
``segment/*/...`` patterns of an arm's segments it must be a segment number j = 1..MAX_SEGMENTS
(``"1"`` .. ``"4"``, counted from the base), or no type is registered for the key.
"""

from __future__ import annotations

import operator
import re

from schemas.messages import (
    MAX_SEGMENTS,
    ChainEstimate,
    ChainReference,
    EStop,
    Health,
    ImuAngles,
    ImuRaw,
    Message,
    MocapAngle,
    MocapPose,
    PressureCommand,
    PressureMeasured,
    Reference,
    SegmentWires,
    SimChainTruth,
    SimTruth,
    StateEstimate,
    ValveStatus,
    WireSample,
)

PREFIX = "softfuse"
DEFAULT_ROBOT = "trunk"
_SEGMENT = re.compile(r"^[A-Za-z0-9_.-]+$")

#: relative key pattern -> message type, as DESIGN.md's key table
REGISTRY: dict[str, type[Message]] = {
    "imu/*/raw": ImuRaw,
    "imu/angles": ImuAngles,
    "wire/sample": WireSample,
    "mocap/*/pose": MocapPose,
    "mocap/angle": MocapAngle,
    "state/estimate": StateEstimate,
    "control/reference": Reference,
    "valves/command": PressureCommand,
    "valves/applied": PressureCommand,  # what the valves wrote to the DAC, and when
    "valves/measured": PressureMeasured,
    "valves/status": ValveStatus,
    "valves/estop": EStop,
    "health/*": Health,
    "sim/truth": SimTruth,
    "sim/regulators": PressureCommand,  # what the emulated DAC tells the simulated regulators
    # an arm of N = 1..MAX_SEGMENTS segments (N = 1 keeps the keys above); * is j = 1..4
    "segment/*/wire": SegmentWires,
    "segment/*/valves/command": PressureCommand,
    "segment/*/valves/applied": PressureCommand,
    "segment/*/valves/measured": PressureMeasured,
    "segment/*/valves/status": ValveStatus,
    "segment/*/valves/estop": EStop,
    #: what segment j's emulated DAC tells its simulated regulators (softfuse sim --robot-file)
    "segment/*/sim/regulators": PressureCommand,
    "chain/estimate": ChainEstimate,
    "chain/reference": ChainReference,  # the arm's tip reference, for chain_lqg
    "sim/chain_truth": SimChainTruth,  # the simulated arm's truth (softfuse sim --robot-file)
}

#: first key segment of every per-segment key ``segment/{j}/...``
SEGMENT_ROOT = "segment"
#: the ``what`` of ``segment_valves(j, what)``: the per-segment twins of ``valves/{what}``
SEGMENT_VALVE_KEYS = ("command", "applied", "measured", "status", "estop")
_SEGMENT_NUMBERS = {str(j): j for j in range(1, MAX_SEGMENTS + 1)}


def _segment(value: str, what: str) -> str:
    if not _SEGMENT.match(value):
        raise ValueError(
            f"{what} {value!r} is not a valid key segment (letters, digits, '_', '.', '-')"
        )
    return value


def full_key(robot: str, relative: str) -> str:
    """``softfuse/{robot}/{relative}``."""
    return f"{PREFIX}/{_segment(robot, 'robot name')}/{relative}"


def all_keys(robot: str) -> str:
    """Key expression matching every softfuse key of one robot."""
    return f"{PREFIX}/{_segment(robot, 'robot name')}/**"


def imu_raw(device: str) -> str:
    return f"imu/{_segment(device, 'IMU device')}/raw"


def mocap_pose(body: str) -> str:
    return f"mocap/{_segment(body, 'mocap body')}/pose"


def health(service: str) -> str:
    """``health/{service}``: a service's Health (an instance's own name: ``health/valves.1``)."""
    return f"health/{_segment(service, 'service name')}"


#: between a service's name and its instance's in a process name (``valves.1``)
INSTANCE_SEPARATOR = "."
_INSTANCE = re.compile(r"^[A-Za-z0-9_-]+$")


def split_instance(name: str) -> tuple[str, str]:
    """A process name as (service, instance): ``"valves.1"`` -> ``("valves", "1")``, a plain
    ``"valves"`` -> ``("valves", "")``. The name is one key segment (its Health is on
    ``health/{name}``); the instance is letters, digits, '_' and '-' (no further '.').

    Raises
    ------
    ValueError
        If the service or the instance part is empty or has other characters.
    """
    service, dot, instance = name.partition(INSTANCE_SEPARATOR)
    if not _SEGMENT.match(service):
        raise ValueError(f"service name {service!r} of {name!r} is not a valid key segment "
                         "(letters, digits, '_', '-')")
    if dot and not _INSTANCE.match(instance):
        raise ValueError(f"instance {instance!r} of {name!r} must be letters, digits, '_' or "
                         f"'-' (as in 'valves{INSTANCE_SEPARATOR}1')")
    return service, instance


def _segment_number(j: int) -> int:
    """``j`` as a segment number 1..MAX_SEGMENTS, or ValueError."""
    try:
        number = operator.index(j)  # any integer (numpy's too); not a float or a string
    except TypeError:
        number = None
    if number is None or isinstance(j, bool):
        raise ValueError(f"segment number must be an integer 1..{MAX_SEGMENTS}, got {j!r}")
    if not 1 <= number <= MAX_SEGMENTS:
        raise ValueError(
            f"segment number {number} is outside 1..{MAX_SEGMENTS} (counted from the base)"
        )
    return number


def segment_wire(j: int) -> str:
    """``segment/{j}/wire``: the three draw wires of segment ``j`` (1..MAX_SEGMENTS).

    Raises
    ------
    ValueError
        If ``j`` is not an integer 1..MAX_SEGMENTS.
    """
    return f"{SEGMENT_ROOT}/{_segment_number(j)}/wire"


def segment_valves(j: int, what: str) -> str:
    """``segment/{j}/valves/{what}``: segment ``j``'s twin of ``valves/{what}``.

    Parameters
    ----------
    j : int
        The segment, 1..MAX_SEGMENTS, counted from the base.
    what : str
        One of ``SEGMENT_VALVE_KEYS``: "command", "applied", "measured", "status", "estop".

    Raises
    ------
    ValueError
        If ``j`` is not an integer 1..MAX_SEGMENTS or ``what`` is not one of those.
    """
    number = _segment_number(j)
    if what not in SEGMENT_VALVE_KEYS:
        raise ValueError(
            f"unknown valves key {what!r}: expected one of {', '.join(SEGMENT_VALVE_KEYS)}"
        )
    return f"{SEGMENT_ROOT}/{number}/valves/{what}"


def segment_sim_regulators(j: int) -> str:
    """``segment/{j}/sim/regulators``: segment ``j``'s twin of ``sim/regulators`` (what its
    valve service's emulated DAC tells the simulated arm's regulators).

    Raises
    ------
    ValueError
        If ``j`` is not an integer 1..MAX_SEGMENTS.
    """
    return f"{SEGMENT_ROOT}/{_segment_number(j)}/sim/regulators"


def alive(service: str) -> str:
    """Liveliness token key of a service (no message type: presence only)."""
    return f"alive/{_segment(service, 'service name')}"


IMU_ANGLES = "imu/angles"
WIRE_SAMPLE = "wire/sample"
MOCAP_ANGLE = "mocap/angle"
STATE_ESTIMATE = "state/estimate"
CONTROL_REFERENCE = "control/reference"
VALVES_COMMAND = "valves/command"
VALVES_APPLIED = "valves/applied"
VALVES_MEASURED = "valves/measured"
VALVES_STATUS = "valves/status"
VALVES_ESTOP = "valves/estop"
SIM_TRUTH = "sim/truth"
SIM_REGULATORS = "sim/regulators"
CHAIN_ESTIMATE = "chain/estimate"
CHAIN_REFERENCE = "chain/reference"
SIM_CHAIN_TRUTH = "sim/chain_truth"


def relative_key(key: str) -> str:
    """Strip ``softfuse/{robot}/`` from a full key; a relative key is returned unchanged."""
    parts = key.split("/")
    if len(parts) > 2 and parts[0] == PREFIX:
        return "/".join(parts[2:])
    return key


_relative = relative_key  # for the functions whose argument is named relative_key


def segment_of(relative_key: str) -> int | None:
    """The segment number j of a ``segment/{j}/...`` key (full or relative), else None.

    Raises
    ------
    ValueError
        If the key starts with ``segment`` but its j is not "1" .. "4" (no sign, no leading
        zero) or nothing follows it.
    """
    parts = _relative(relative_key).split("/")
    if parts[0] != SEGMENT_ROOT:
        return None
    if len(parts) < 3 or parts[1] not in _SEGMENT_NUMBERS:
        raise ValueError(
            f"{relative_key!r} is not a segment/{{j}}/... key with j in 1..{MAX_SEGMENTS}"
        )
    return _SEGMENT_NUMBERS[parts[1]]


def _matches(pattern: str, relative: str) -> bool:
    p_parts = pattern.split("/")
    k_parts = relative.split("/")
    if len(p_parts) != len(k_parts):
        return False
    return all(p == "*" or p == k for p, k in zip(p_parts, k_parts, strict=True))


def message_type(key: str) -> type[Message]:
    """The message type carried on ``key`` (full or relative).

    Raises
    ------
    KeyError
        If no registry pattern matches the key, or a ``segment/{j}/...`` key's j is not
        "1" .. "4", or a chunk of it is a wildcard (``*``, ``**``, ``$*``): a put on a key
        expression reaches every subscriber it intersects (a put on
        ``softfuse/**/valves/command`` would reach the valves of every robot, and past an
        access-control rule that names ``softfuse/*/valves/command``, which does not include
        it), so no sample of a wildcard key is taken as a message.
    """
    if "*" in key:   # no chunk of a sample's key holds one (``_SEGMENT``)
        raise KeyError(f"{key!r} is a key expression with wildcards, not a sample's key")
    relative = relative_key(key)
    for pattern, cls in REGISTRY.items():
        if _matches(pattern, relative):
            is_segment_key = pattern.startswith(f"{SEGMENT_ROOT}/")
            if is_segment_key and relative.split("/")[1] not in _SEGMENT_NUMBERS:
                raise KeyError(
                    f"no message type is registered for key {key!r}: its segment must be one"
                    f" of {', '.join(_SEGMENT_NUMBERS)}"
                )
            return cls
    raise KeyError(f"no message type is registered for key {key!r}")


def key_disagreement(key: str, message: Message) -> tuple[str, str] | None:
    """Where ``message`` contradicts the key it arrived on, as (field, problem), else None.

    A ``SegmentWires`` must name its key's segment: on ``segment/2/wire``, ``segment`` is 2.
    Meant for ``codec.decode``, to reject a disagreeing message as it rejects a malformed one.

    Parameters
    ----------
    key : str
        The key (full or relative) the message arrived on.
    message : Message
        The message decoded from it.

    Raises
    ------
    ValueError
        If ``key`` starts with ``segment`` but is not a valid ``segment/{j}/...`` key.
    """
    if isinstance(message, SegmentWires):
        j = segment_of(key)
        if j is None:
            return "segment", f"a SegmentWires belongs on segment/{{j}}/wire, not on {key!r}"
        if message.segment != j:
            return "segment", f"segment {message.segment} disagrees with the key's segment {j}"
    return None
