"""MAVLink on the wire: decoding, encoding, framing, health bitmasks."""
