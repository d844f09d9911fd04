"""Aiding measurements, one module each: a pure ``observe`` (the maths) and a ``*Control`` (the policy)."""
