"""Simulated hardware at its real interfaces: a camera that renders images, a base that speaks CAN, replay."""
