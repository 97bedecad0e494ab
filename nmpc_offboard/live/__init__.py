"""The live view of a flight on the controller's side: the vehicle's 3-D scene for Foxglove and
the layout users import. The channels themselves (the log's) are :mod:`flight_logs.live`'s;
this package adds what needs the vehicle (rotor geometry, Ω_max, the NMPC's bounds), built from
the records the controller already writes. The numerics never import it."""
