"""Image processing on camera frames: target point detection, identification and tracking."""
