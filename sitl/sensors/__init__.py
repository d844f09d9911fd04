"""Sensor error models (IMU, magnetometer, barometer, board temperature, vibration)."""
