"""MAVSDK-Python (pinned in the test extra) flies `apc mock-vehicle` through its offboard
sequence, and the mock answers every stage as PX4 SIH does (the reference in
tests/mavsdk_sequence.py, measured on PX4 SIH with the same sequence).

Skipped, with one line, where the mavsdk wheel is not installed or its native library cannot
load."""

from __future__ import annotations

import threading

import pytest

from firmware_bridge.mock.vehicle import MockConfig, MockVehicle
from tests.conftest import free_udp_port
from tests.mavsdk_sequence import PX4_SIH, fly_offboard

LOOPBACK = "127.0.0.1"


def _mavsdk_or_skip() -> None:
    try:
        import mavsdk  # noqa: F401  (loads libcmavsdk)
    except (ImportError, OSError) as exc:
        pytest.skip(f"MAVSDK-Python cannot run here ({type(exc).__name__}: {exc}); "
                    "pip install '.[test]' installs mavsdk==4.1.0")


def test_mavsdk_flies_the_mock_through_its_offboard_sequence_as_it_flies_px4():
    _mavsdk_or_skip()
    port = free_udp_port()
    vehicle = MockVehicle(MockConfig(listen=(LOOPBACK, 0), target=(LOOPBACK, port)))
    stop = threading.Event()
    thread = threading.Thread(target=vehicle.serve_forever, args=(stop,), daemon=True)
    thread.start()
    try:
        answers = fly_offboard(f"udpin://{LOOPBACK}:{port}")
    finally:
        stop.set()
        thread.join(timeout=10)
        vehicle.close()
    assert answers == PX4_SIH
    modes = set(vehicle.trajectory()["mode"])
    assert {"OFFBOARD", "AUTO_LAND"} <= modes                     # flown, then landed by itself
    snap = vehicle.snapshot()
    assert not snap["armed"] and snap["landed"]
    assert snap["stats"]["commands"] > 0
