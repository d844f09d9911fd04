"""Health: the built-in test (its checks and monitor), the power-on self-test and the fault log.

No MAVLink here: mav_ahrs/io/mavlink/health_bits.py maps the faults to the wire."""
