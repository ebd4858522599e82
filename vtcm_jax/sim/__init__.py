"""MuJoCo / MJX scenes standing in for the paper's UR5 + Panda set-up."""
