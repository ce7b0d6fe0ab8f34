"""What the autopilot does: PX4's modes and parameters, and how its velocity answers a setpoint."""
