"""Fidelity levels (2D section, 4/2/1 mm gripper) and moving designs between grids."""
