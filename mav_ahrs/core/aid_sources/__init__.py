"""Aiding measurements, one module each: a pure ``observe`` (the maths) and a ``*Control`` (the policy:
its ``step(ctx)`` decides start, reject, reset and the gain mask; ``context.AidContext`` is what it sees
of the filter)."""
