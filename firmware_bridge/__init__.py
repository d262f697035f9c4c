"""The MAVLink bridge: flies the generated controller at 30 Hz against PX4 or the mock."""
