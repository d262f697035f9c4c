"""MAVSDK-Python's offboard sequence, stage by stage, as a script that flies PX4 would run it.

connect, wait for ``health_all_ok``, read the flight mode, arm, set an attitude setpoint,
start offboard, hold for ``hold_s`` streaming it, stop offboard, land, wait for the disarm that
follows the landing, disarm. :func:`fly_offboard` returns what the vehicle answered at each
stage as plain values (result names, modes, flags), so that the mock's answers can be compared
with PX4 SIH's (:data:`PX4_SIH`).
"""

from __future__ import annotations

import time

#: What PX4 SIH answered at each stage (`fly_offboard("udpin://127.0.0.1:14540")` inside
#: `with Px4Sitl():`, PX4-Autopilot main 02e73e3b6f, MAVSDK 4.1.0, 2026-12-24).
#: PX4 also ACKed COMMAND_LONGs with NaN in the unused parameters as ACCEPTED (REQUEST_MESSAGE
#: 242, SET_MESSAGE_INTERVAL, ARM_DISARM), and sent HOME_POSITION about every 1.5 s.
PX4_SIH = {"health_all_ok": True, "mode_before": "HOLD", "arm": "SUCCESS",
           "offboard_start": "SUCCESS", "mode_in_offboard": "OFFBOARD", "in_air": True,
           "offboard_stop": "SUCCESS", "land": "SUCCESS", "disarmed_after_land": True,
           "disarm": "SUCCESS"}


def _result(call) -> str:
    """The name of an action or offboard result (a raised error carries its result)."""
    from mavsdk.exceptions import MavsdkError
    try:
        return getattr(call(), "name", "SUCCESS")
    except MavsdkError as exc:                  # ActionError, OffboardError: .result
        result = getattr(exc, "result", exc.args[0] if exc.args else None)
        return getattr(result, "name", str(result))


def _until(predicate, timeout_s: float, period_s: float = 0.1) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(period_s)
    return predicate()


def fly_offboard(url: str, thrust: float = 0.5, hold_s: float = 3.0,
                 health_s: float = 30.0, land_s: float = 40.0) -> dict:
    """MAVSDK's offboard sequence against the autopilot at ``url`` (e.g. ``udpin://127.0.0.1:
    14540``); returns each stage's answer (see :data:`PX4_SIH`). Every wait is bounded."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Attitude, Offboard
    from mavsdk.plugins.telemetry import Telemetry

    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    try:
        sdk.add_any_connection(url)
        system = sdk.first_autopilot(20.0)
        if system is None:
            return {"connected": False}
        tel, action, offboard = Telemetry(system), Action(system), Offboard(system)
        out = {"health_all_ok": _until(tel.health_all_ok, health_s)}
        out["mode_before"] = tel.flight_mode().name
        out["arm"] = _result(action.arm)
        setpoint = Attitude(0.0, 0.0, 0.0, thrust)
        offboard.set_attitude(setpoint)
        out["offboard_start"] = _result(offboard.start)
        modes, end = set(), time.monotonic() + hold_s
        while time.monotonic() < end:
            offboard.set_attitude(setpoint)
            modes.add(tel.flight_mode().name)
            time.sleep(0.05)
        out["mode_in_offboard"] = "OFFBOARD" if "OFFBOARD" in modes else sorted(modes)
        out["in_air"] = bool(tel.in_air())
        out["offboard_stop"] = _result(offboard.stop)
        out["land"] = _result(action.land)
        out["disarmed_after_land"] = _until(lambda: not tel.armed(), land_s)
        out["disarm"] = _result(action.disarm)
        return out
    finally:
        sdk.destroy()
