"""MAVLink I/O: the transport (the only sockets), the codec, setpoints, commands, telemetry streams and
the vehicle status as its messages tell it. Imports only the foundations and pymavlink."""
