"""flight_logs: MCAP recording of every exchange of a flight, inspection, plots and recovery.

A leaf package: it knows MCAP, channels and schemas and imports nothing of ``nmpc_offboard`` or
``sitl_stub`` (the ``flight-log replay`` subcommand reaches the controller through one lazy
import). Importing it has no side effects.
"""

__version__ = "0.1.0"

from flight_logs.errors import FlightLogError, LogReadError, LogWriteError
from flight_logs.recorder import NullRecorder, Recorder
from flight_logs.writer import FlightLogWriter

__all__ = ["FlightLogError", "FlightLogWriter", "LogReadError", "LogWriteError", "NullRecorder",
           "Recorder", "__version__"]
