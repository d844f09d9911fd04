"""The edges: MAVLink codec, transports, MQTT, log readers. Wire units become SI here, once."""
