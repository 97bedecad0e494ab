"""nmpc-offboard: nonlinear MPC with interval constraint satisfaction for quadcopters.

The package holds the vehicle model of the paper (eqs. (2), (3), (19)), the constraint
satisfaction of Algorithm 1, the NMPC of Problem 1, the estimator, the MAVLink codec and the
offboard loop. Importing it has no side effects.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
