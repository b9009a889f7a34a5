"""Everything that computes. Pure Python + numpy/casadi/torch/pybullet; never imports ROS."""
