"""Built-in survey simulator with ground truth: terrain, trajectory, MBES and nav sensors."""
