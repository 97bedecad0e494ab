"""sitl_stub: a MAVLink software-in-the-loop quadcopter that integrates the uncertain model (19).

It behaves on the wire like PX4 SITL (HEARTBEAT, telemetry streams, commands, offboard rules,
failsafe, signing) and imports the model, parameters, frames, codec and transport from
``nmpc_offboard`` — never the controller's loop, NMPC or estimator. Entry points:
:class:`sitl_stub.vehicle.Vehicle` (in-process, injected time) and the ``sitl-stub`` CLI.
"""

__version__ = "0.1.0"
