"""wmr-hil: homography-based visual servoing of wheeled mobile robots, hardware in the loop.

The method is Fang, Dixon, Dawson & Chen, "Homography-Based Visual Servoing of Wheeled Mobile
Robots", IEEE CDC 2002. ``wmr_hil.geometry``, ``wmr_hil.control`` and ``wmr_hil.kinematics`` hold
the paper's math as pure functions; ``wmr_hil.nodes`` holds the thin processes around it.
"""

__version__ = "0.1.0"
