"""A UR e-Series controller emulator on loopback: RTDE v2, dashboard and script ports.

For testing the `ur-rtde` backend and benchmarking without an arm (docs/UR.md).
"""
