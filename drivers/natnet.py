"""OptiTrack NatNet over UDP: the connect handshake and FRAMEOFDATA parsing (3.x and 4.1).

Facts from ../shared/HARDWARE.md: command port 1510, data port 1511, multicast 239.255.42.99;
each packet starts with ``<H message_id><H n_bytes>``. CONNECT carries "Ping" and the client's
NatNet version at bytes 265-268 of its 270-byte payload; SERVERINFO answers with the app name
(256 B), the server version (4 B) and the NatNet version (4 B), which selects the frame parser.
In NatNet 4.1+ every section count of a frame is followed by a 4-byte byte count.
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass

from drivers.errors import DeviceError, DeviceNotFound

NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST, NAT_RESPONSE = 0, 1, 2, 3
NAT_REQUEST_MODELDEF, NAT_MODELDEF, NAT_REQUEST_FRAMEOFDATA, NAT_FRAMEOFDATA = 4, 5, 6, 7
NAT_MESSAGESTRING, NAT_DISCONNECT, NAT_KEEPALIVE = 8, 9, 10
COMMAND_PORT, DATA_PORT = 1510, 1511
MULTICAST_GROUP = "239.255.42.99"
RIGID_BODY = struct.Struct("<i3f4ffh")  # id, x y z, qx qy qz qw, mean marker error, params
LABELED_MARKER = struct.Struct("<i3ffhf")


@dataclass(frozen=True, slots=True)
class RigidBody:
    id: int
    position_m: tuple[float, float, float]
    orientation_xyzw: tuple[float, float, float, float]
    marker_error_m: float
    tracking_valid: bool


@dataclass(frozen=True, slots=True)
class Frame:
    frame_number: int
    rigid_bodies: tuple[RigidBody, ...]
    timestamp_s: float
    stamp_camera_mid_exposure: int
    stamp_data_received: int
    stamp_transmit: int


class _Reader:
    def __init__(self, data: bytes, where: str) -> None:
        self.data = data
        self.pos = 0
        self.where = where

    def take(self, fmt: str | struct.Struct) -> tuple:
        st = fmt if isinstance(fmt, struct.Struct) else struct.Struct(fmt)
        end = self.pos + st.size
        if end > len(self.data):
            raise DeviceError("udp", self.where,
                              f"truncated NatNet frame: {len(self.data)} bytes, needed {end} "
                              f"at offset {self.pos}")
        out = st.unpack_from(self.data, self.pos)
        self.pos = end
        return out

    def cstring(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise DeviceError("udp", self.where, "truncated NatNet frame: unterminated name")
        text = self.data[self.pos:end].decode("utf-8", "replace")
        self.pos = end + 1
        return text


def _version_at_least(version: tuple[int, ...], major: int, minor: int) -> bool:
    return (version[0], version[1]) >= (major, minor)


def parse_frame(payload: bytes, version: tuple[int, int, int, int],
                where: str = "natnet") -> Frame:
    """Parse a FRAMEOFDATA payload (after the 4-byte header) of NatNet ``version``."""
    r = _Reader(payload, where)
    sized = _version_at_least(version, 4, 1)

    def count() -> int:
        (n,) = r.take("<i")
        if sized:
            r.take("<i")  # byte count of the section
        if n < 0 or n > 100_000:
            raise DeviceError("udp", where, f"corrupted NatNet frame: section count {n}")
        return n

    (frame_number,) = r.take("<i")
    for _ in range(count()):  # marker sets
        r.cstring()
        (n_markers,) = r.take("<i")
        r.take(f"<{3 * n_markers}f")
    n_other = count()  # legacy other markers
    r.take(f"<{3 * n_other}f")
    bodies = []
    for _ in range(count()):
        rid, x, y, z, qx, qy, qz, qw, err, params = r.take(RIGID_BODY)
        bodies.append(RigidBody(rid, (x, y, z), (qx, qy, qz, qw), err, bool(params & 1)))
    for _ in range(count()):  # skeletons: not used by softfuse
        raise DeviceError("udp", where, "skeletons in the frame are not supported")
    if sized:
        for _ in range(count()):  # assets (4.1+)
            raise DeviceError("udp", where, "assets in the frame are not supported")
    for _ in range(count()):  # labeled markers: id, x y z, size, params, residual (3.0+)
        r.take(LABELED_MARKER)
    for _ in range(count()):  # force plates
        raise DeviceError("udp", where, "force plates in the frame are not supported")
    for _ in range(count()):  # devices
        raise DeviceError("udp", where, "devices in the frame are not supported")
    r.take("<II")  # timecode, sub-timecode
    (timestamp,) = r.take("<d")
    mid, received, transmit = r.take("<QQQ")
    r.take("<h")  # frame params
    return Frame(frame_number, tuple(bodies), timestamp, mid, received, transmit)


def connect_packet(client_version: tuple[int, int, int, int] = (4, 1, 0, 0)) -> bytes:
    payload = bytearray(270)
    payload[0:4] = b"Ping"
    payload[265:269] = bytes(client_version)
    return struct.pack("<HH", NAT_CONNECT, len(payload)) + bytes(payload)


class NatNetClient:
    """Unicast NatNet client: CONNECT to the server's command port, frames on a data socket.

    Parameters
    ----------
    server : str
        Motive's address.
    command_port : int
        The server's command port (1510).
    data_port : int
        Local port the frames arrive on (1511; 0 picks a free one and tells the server by
        sending CONNECT from the data socket itself).
    multicast_group : str or None
        Join this group for frames instead of unicast.
    timeout_s : float
        How long to wait for SERVERINFO and for each frame.
    """

    def __init__(self, server: str = "127.0.0.1", command_port: int = COMMAND_PORT,
                 data_port: int = DATA_PORT, multicast_group: str | None = None,
                 timeout_s: float = 1.0) -> None:
        self.server = server
        self.command_port = command_port
        self.where = f"{server}:{command_port}"
        self.timeout_s = timeout_s
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("0.0.0.0" if multicast_group else "127.0.0.1", data_port))
        if multicast_group:
            mreq = socket.inet_aton(multicast_group) + socket.inet_aton("0.0.0.0")
            self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        self.sock.settimeout(timeout_s)
        self.version: tuple[int, int, int, int] | None = None
        self.server_app = ""
        self.corrupted = 0

    def connect(self) -> tuple[int, int, int, int]:
        """Handshake; returns the server's NatNet version."""
        try:
            self.sock.sendto(connect_packet(), (self.server, self.command_port))
        except OSError as exc:
            raise DeviceNotFound("udp", self.where, f"cannot send CONNECT ({exc})") from None
        while True:
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                raise DeviceNotFound("udp", self.where,
                                     f"no SERVERINFO within {self.timeout_s} s") from None
            except OSError as exc:  # ICMP port unreachable: nobody listens
                raise DeviceNotFound("udp", self.where, f"no NatNet server ({exc})") from None
            if len(data) < 4:
                continue
            message_id, _ = struct.unpack_from("<HH", data)
            if message_id == NAT_SERVERINFO:
                if len(data) < 4 + 264:
                    raise DeviceError("udp", self.where, f"SERVERINFO of {len(data)} bytes")
                self.server_app = data[4:260].split(b"\0", 1)[0].decode("utf-8", "replace")
                self.version = tuple(data[264:268])  # type: ignore[assignment]
                return self.version

    def next_frame(self) -> Frame | None:
        """The next FRAMEOFDATA; None after a timeout; corrupted frames are counted, skipped."""
        if self.version is None:
            raise DeviceError("udp", self.where, "not connected")
        while True:
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                return None
            if len(data) < 4:
                self.corrupted += 1
                continue
            message_id, n_bytes = struct.unpack_from("<HH", data)
            if message_id != NAT_FRAMEOFDATA:
                continue
            try:
                return parse_frame(data[4:4 + n_bytes], self.version, self.where)
            except DeviceError:
                self.corrupted += 1

    def close(self) -> None:
        self.sock.close()
