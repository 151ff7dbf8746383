"""The simulated corridor: scene, people, robot path, VLP-16 and RGB-D raycasting."""
