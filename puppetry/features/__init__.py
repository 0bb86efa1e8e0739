"""Input features of the human performer (paper Table 1) and the kinematics under them."""
