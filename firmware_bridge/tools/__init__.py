"""Test and tooling support around the bridge: PX4 SITL started and stopped
(:mod:`.px4_sitl`, ``make sitl``), the rig of identification and validation flights
(:mod:`.rig`) and PX4's own controller flown as the baseline (:mod:`.px4_baseline`).

The bridge never imports these; they import the bridge.
"""
