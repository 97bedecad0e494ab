"""Constraint satisfaction with intervals: Algorithm 1 (codac contractors), the tightened state
bounds, rotor faults as limits, and the guard against codac's rounding mode. Numerics only."""
