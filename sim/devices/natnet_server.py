"""A NatNet server on loopback: answers CONNECT with SERVERINFO and streams FRAMEOFDATA packets
(NatNet 3.1 or 4.1 layout) with the rigid bodies it is given, to the client that connected."""

from __future__ import annotations

import socket
import struct
import threading

from drivers.natnet import (
    NAT_CONNECT,
    NAT_FRAMEOFDATA,
    NAT_SERVERINFO,
    RIGID_BODY,
    RigidBody,
)


def frame_payload(version: tuple[int, int, int, int], frame_number: int,
                  bodies: list[RigidBody], timestamp_s: float, stamps: tuple[int, int, int],
                  marker_sets: tuple[tuple[str, int], ...] = ()) -> bytes:
    """A FRAMEOFDATA payload as Motive writes it (empty skeletons, assets, force plates...)."""
    sized = (version[0], version[1]) >= (4, 1)

    def section(count: int, body: bytes) -> bytes:
        return struct.pack("<i", count) + (struct.pack("<i", len(body)) if sized else b"") + body

    sets = b"".join(name.encode() + b"\0" + struct.pack("<i", n) + bytes(12 * n)
                    for name, n in marker_sets)
    rigid = b"".join(RIGID_BODY.pack(b.id, *b.position_m, *b.orientation_xyzw,
                                     b.marker_error_m, 1 if b.tracking_valid else 0)
                     for b in bodies)
    out = struct.pack("<i", frame_number)
    out += section(len(marker_sets), sets)
    out += section(0, b"")  # legacy other markers
    out += section(len(bodies), rigid)
    out += section(0, b"")  # skeletons
    if sized:
        out += section(0, b"")  # assets
    out += section(0, b"")  # labeled markers
    out += section(0, b"")  # force plates
    out += section(0, b"")  # devices
    out += struct.pack("<IIdQQQh", 0, 0, timestamp_s, *stamps, 0)
    return out


class NatNetServer:
    """Command socket on 127.0.0.1:command_port; frames go to the last client that connected."""

    def __init__(self, version: tuple[int, int, int, int] = (4, 1, 0, 0),
                 command_port: int = 0, app_name: str = "softfuse NatNet emulator") -> None:
        self.version = version
        self.app_name = app_name
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", command_port))
        self.sock.settimeout(0.1)
        self.command_port = self.sock.getsockname()[1]
        self.client: tuple[str, int] | None = None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True, name="natnet-server")
        self.thread.start()

    def _serve(self) -> None:
        while not self.stop.is_set():
            try:
                data, address = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if len(data) >= 4 and struct.unpack_from("<H", data)[0] == NAT_CONNECT:
                self.client = address
                payload = self.app_name.encode()[:255].ljust(256, b"\0")
                payload += bytes((3, 1, 0, 0)) + bytes(self.version)
                self.sock.sendto(struct.pack("<HH", NAT_SERVERINFO, len(payload)) + payload,
                                 address)

    def send_frame(self, frame_number: int, bodies: list[RigidBody], timestamp_s: float,
                   stamps: tuple[int, int, int] = (0, 0, 0)) -> bool:
        """Send one frame to the connected client; False if none connected yet."""
        if self.client is None:
            return False
        payload = frame_payload(self.version, frame_number, bodies, timestamp_s, stamps)
        self.sock.sendto(struct.pack("<HH", NAT_FRAMEOFDATA, len(payload)) + payload,
                         self.client)
        return True

    def send_raw(self, data: bytes) -> None:
        if self.client is not None:
            self.sock.sendto(data, self.client)

    def close(self) -> None:
        self.stop.set()
        self.sock.close()
        self.thread.join(timeout=1.0)
