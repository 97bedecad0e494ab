"""The offboard loop: where MAVLink I/O meets the numerics; its parts and the flight record."""
