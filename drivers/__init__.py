"""Real hardware behind the project's interfaces: cameras (OpenCV), the CAN base, serial adapters."""
