"""Camera model, frames, the planar homography (eqs. 12-17), its decomposition and the depth ratio (28).

Pure functions: no transport, no capture, no clock.
"""
