"""The mocked PX4 vehicle (what PX4 SIH cannot do: wind, bungee, faults) and the demo flight.

Nothing in the bridge imports this package (tests/test_architecture.py checks it).
"""
