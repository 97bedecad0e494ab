"""Offline re-runs of a recorded flight: the controller on the logged telemetry, or the logged
traffic re-sent."""
