"""The MAVLink bridge: telemetry, parameters and commands for ground tools (QGroundControl, MAVProxy)."""
