"""The bridge's serial port (firmware_bridge/serial_link.py) over a paced pseudo-terminal line:
connection strings, packets that arrive in pieces, foreign ids, a line that fails."""

from __future__ import annotations

import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from apc_codegen.errors import UsageError
from firmware_bridge.serial_link import SerialEndpoint, SerialPort, is_serial
from firmware_bridge.streams import NARROW_BYTES_S, plan_streams
from tests.serial_relay import PtyRelay


@pytest.mark.parametrize("text, baud, want", [
    ("serial:///dev/ttyACM0:921600", None, ("/dev/ttyACM0", 921600)),
    ("/dev/ttyUSB0", 57600, ("/dev/ttyUSB0", 57600)),
    ("serial:///dev/ttyS1", 115200, ("/dev/ttyS1", 115200)),
])
def test_serial_connection_strings(text, baud, want):
    ep = SerialEndpoint.parse(text, baud)
    assert (ep.device, ep.baud) == want and is_serial(text)
    assert ep.capacity == want[1] / 10


@pytest.mark.parametrize("text, baud, words", [
    ("/dev/ttyUSB0", None, "no baud rate"),
    ("serial:///dev/ttyUSB0:12345", None, "12345 baud is not a rate"),
    ("serial:///dev/ttyUSB0:57600", 921600, "disagree"),
    ("serial://COM3:57600", None, "is not a device under /dev"),
])
def test_bad_serial_connection_strings_say_what_is_wrong(text, baud, words):
    with pytest.raises(ValueError, match=words):
        SerialEndpoint.parse(text, baud)


def _writer(device):
    import os
    fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    return fd, mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def _collect(port, pred, limit=10.0):
    got, end = [], time.monotonic() + limit
    while not pred(got) and time.monotonic() < end:
        got += port.receive(0.05)
    return got


def test_packets_cross_a_paced_line_in_pieces_and_only_the_autopilots_count():
    import os
    with PtyRelay(57600, buffer_s=1.0) as line:          # 1.7 kB at once: 0.3 s of line
        port = SerialPort(SerialEndpoint(line.bridge_device, 57600), autopilot=(1, 1))
        fd, mav = _writer(line.px4_device)
        stranger = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
        blob = b""
        for i in range(40):
            blob += mav.heartbeat_encode(2, 12, 0, i, 4).pack(mav)
            blob += stranger.heartbeat_encode(2, 12, 0, i, 4).pack(stranger)
        for i in range(0, len(blob), 7):                 # 7-byte pieces
            os.write(fd, blob[i:i + 7])
        got = _collect(port, lambda g: len(g) >= 40 and port.stats.foreign >= 40)
        os.close(fd)
        assert [m.custom_mode for m in got] == list(range(40))
        assert port.stats.foreign == 40 and port.stats.bad_crc == 0
        assert port.load()["in_bytes_per_s"] > 0 and line.dropped == [0, 0]
        port.close()


def test_what_the_bridge_sends_reaches_the_other_end():
    with PtyRelay(921600) as line:
        port = SerialPort(SerialEndpoint(line.bridge_device, 921600))
        peer = SerialPort(SerialEndpoint(line.px4_device, 921600), autopilot=(255, 191))
        for i in range(20):
            port.send(port.mav.heartbeat_encode(18, 8, 0, i, 4))
        got = _collect(peer, lambda g: len(g) >= 20)
        assert [m.custom_mode for m in got] == list(range(20))
        assert port.stats.sent == 20 and port.stats.unsent == 0
        port.close()
        peer.close()


def test_a_line_that_fails_is_closed_with_one_reason_and_nothing_more_arrives():
    line = PtyRelay(57600)
    port = SerialPort(SerialEndpoint(line.bridge_device, 57600))
    line.close()                                      # both ends gone: EIO / EOF
    end = time.monotonic() + 5.0
    while port.error is None and time.monotonic() < end:
        port.receive(0.05)
    assert port.error is not None and "the line failed" in port.error
    assert "\n" not in port.error and port.receive(0.01) == []
    port.send(port.mav.heartbeat_encode(18, 8, 0, 0, 4))   # and sending is harmless
    assert port.stats.unsent >= 1


def test_a_missing_device_is_named():
    with pytest.raises(UsageError, match="cannot open /dev/nonexistent-tty"):
        SerialPort(SerialEndpoint("/dev/nonexistent-tty", 57600))


def test_a_narrow_line_asks_for_one_state_per_step_and_turns_the_rest_off():
    narrow = plan_streams(5760.0, 50.0, 100.0, False, False, 1 / 30)
    wide = plan_streams(92160.0, 50.0, 100.0, True, False, 1 / 30)
    assert 5760.0 < NARROW_BYTES_S < 92160.0
    assert dict(narrow.required) == {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
                                     mavlink.MAVLINK_MSG_ID_ATTITUDE: 30.0}
    assert narrow.quiet and not wide.quiet
    seen = {"HEARTBEAT": 5, "HIGHRES_IMU": 400, "ATTITUDE": 800, "VFR_HUD": 40,
            "COMMAND_ACK": 2, "NOT_A_MESSAGE": 1}
    off = narrow.turn_off(seen)
    assert off == sorted(off, key=lambda i: [mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
                                             mavlink.MAVLINK_MSG_ID_VFR_HUD].index(i))
    assert set(off) == {mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, mavlink.MAVLINK_MSG_ID_VFR_HUD}
    assert wide.turn_off(seen) == []
    assert mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION in dict(wide.required)
