"""NatNet client against the loopback server: handshake, 3.1 and 4.1 frames, faults."""

from __future__ import annotations

import struct

import pytest

from drivers.errors import DeviceError, DeviceNotFound
from drivers.natnet import NAT_FRAMEOFDATA, NatNetClient, RigidBody, parse_frame
from sim.devices.natnet_server import NatNetServer, frame_payload

BODIES = [
    RigidBody(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0002, True),
    RigidBody(2, (0.04, 0.16, -0.001), (0.2474, 0.0, 0.0, 0.9689), 0.0003, False),
]


def test_a_hand_built_3_1_frame_parses():
    """Bytes written out with struct here, independently of the emulator's builder."""
    body = struct.pack("<i3f4ffh", 7, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, 0.001, 1)
    payload = (struct.pack("<i", 99) + struct.pack("<i", 1) + b"arm\0" + struct.pack("<i", 1)
               + struct.pack("<3f", 0.1, 0.2, 0.3) + struct.pack("<i", 0)
               + struct.pack("<i", 1) + body + struct.pack("<i", 0)  # skeletons
               + struct.pack("<i", 1) + struct.pack("<i3ffhf", 5, 1, 2, 3, 0.01, 0, 0.0)
               + struct.pack("<i", 0) + struct.pack("<i", 0)
               + struct.pack("<IIdQQQh", 0, 0, 12.5, 1, 2, 3, 0))
    frame = parse_frame(payload, (3, 1, 0, 0))
    assert frame.frame_number == 99 and frame.timestamp_s == 12.5
    (rb,) = frame.rigid_bodies
    assert rb.id == 7 and rb.position_m == (1.0, 2.0, 3.0) and rb.tracking_valid
    assert (frame.stamp_camera_mid_exposure, frame.stamp_transmit) == (1, 3)


@pytest.mark.parametrize("version", [(3, 1, 0, 0), (4, 1, 0, 0)])
def test_handshake_and_frames_over_udp(version):
    server = NatNetServer(version=version)
    client = NatNetClient("127.0.0.1", server.command_port, data_port=0, timeout_s=1.0)
    try:
        assert client.connect() == version
        assert client.server_app == "softfuse NatNet emulator"
        for n in range(3):
            assert server.send_frame(100 + n, BODIES, 0.01 * n, (n, n + 1, n + 2))
        frames = [client.next_frame() for _ in range(3)]
        assert [f.frame_number for f in frames] == [100, 101, 102]
        tip = frames[1].rigid_bodies[1]
        assert tip.id == 2 and tip.tracking_valid is False
        assert tip.orientation_xyzw == pytest.approx((0.2474, 0.0, 0.0, 0.9689), abs=1e-6)
    finally:
        client.close()
        server.close()


def test_versions_differ_on_the_wire():
    a = frame_payload((3, 1, 0, 0), 1, BODIES, 0.0, (0, 0, 0))
    b = frame_payload((4, 1, 0, 0), 1, BODIES, 0.0, (0, 0, 0))
    assert len(b) > len(a)  # 4.1 adds byte counts and the assets section
    with pytest.raises(DeviceError):
        parse_frame(b, (3, 1, 0, 0))  # read with the wrong layout: caught, not garbage


def test_truncated_and_corrupted_frames_are_counted_and_skipped():
    server = NatNetServer()
    client = NatNetClient("127.0.0.1", server.command_port, data_port=0, timeout_s=0.5)
    try:
        client.connect()
        good = frame_payload(server.version, 5, BODIES, 0.0, (0, 0, 0))
        server.send_raw(struct.pack("<HH", NAT_FRAMEOFDATA, len(good)) + good[:30])  # truncated
        server.send_raw(b"\x07")  # shorter than a header
        server.send_frame(6, BODIES, 0.0)
        frame = client.next_frame()
        assert frame.frame_number == 6
        assert client.corrupted == 2
        with pytest.raises(DeviceError, match="truncated NatNet frame"):
            parse_frame(good[:30], server.version, "127.0.0.1:1510")
    finally:
        client.close()
        server.close()


def test_no_server_names_the_address():
    client = NatNetClient("127.0.0.1", 9, data_port=0, timeout_s=0.3)  # nothing on port 9
    try:
        with pytest.raises(DeviceNotFound, match=r"127.0.0.1:9"):
            client.connect()
    finally:
        client.close()


def test_server_gone_gives_timeouts_not_hangs():
    server = NatNetServer()
    client = NatNetClient("127.0.0.1", server.command_port, data_port=0, timeout_s=0.2)
    try:
        client.connect()
        server.close()
        assert client.next_frame() is None
    finally:
        client.close()


def test_bending_angle_from_two_bodies():
    import math

    from scipy.spatial.transform import Rotation

    from services.mocap.service import bending_angle_rad

    base = Rotation.from_euler("z", 30, degrees=True)  # the base may sit turned in the room
    for q in (0.0, 0.3, -0.7):
        tip = base * Rotation.from_rotvec((-q, 0.0, 0.0))
        angle = bending_angle_rad(base.as_quat(), tip.as_quat(), (-1.0, 0.0, 0.0))
        assert angle == pytest.approx(q, abs=1e-12)
    assert math.isfinite(bending_angle_rad((0, 0, 0, 1), (0, 0, 0, 1), (1, 0, 0)))
