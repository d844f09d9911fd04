"""The demo (``mav-ahrs demo``, scripts/demo): the SITL feeder, the service, the live view and the
closing table (run.py), and the live view itself (live.py)."""
