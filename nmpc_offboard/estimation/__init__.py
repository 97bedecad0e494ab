"""State estimation: the EKF over the states (5a), its process and measurement models, the rotor
speeds the vehicle applied and the health of its motors. Numerics only: no MAVLink, no sockets."""
