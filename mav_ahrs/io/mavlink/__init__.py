"""MAVLink at the edge: decoding, encoding, framing, signatures."""
