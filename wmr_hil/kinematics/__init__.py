"""Robot kinematics: the unicycle of the paper, drive models and odometry. Pure functions."""
