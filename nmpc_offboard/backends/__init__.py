"""Fast solver backends for Problem 1 (DESIGN.md §8), built from the same
:class:`~nmpc_offboard.ocp.OcpDescription` as the IPOPT reference backend.

- :mod:`.layout` — the stage-wise (augmented) form of the description that structure-exploiting
  solvers need.
- :mod:`.rti` — real-time iteration: one Gauss-Newton QP per step (HPIPM, or condensed + daqp),
  a full SQP at start-up and after a reference jump.
- :mod:`.fatrop` — fatrop on the stage-wise NLP, with capped iterations.
- :mod:`.codegen` — generated C compiled with the system compiler, cached per configuration.
"""
