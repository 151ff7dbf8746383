"""The simulated corridor: scene, people, robot path, VLP-16 and RGB-D raycasting.

Modules, one job each:

``scene``      the static corridor as solid boxes (walls with door recesses, pillars, cabinets), its
               raycasting BVH and the visibility-aware surface sampling (the ground-truth static map)
``materials``  textured albedo and LiDAR reflectivity of the static surfaces
``people``     articulated person meshes (and carts) posed at any time
``paths``      polyline walking paths (once / back and forth / loop)
``robot``      the robot's stand / drive / turn schedule, a closed-form pose over time
``odometry``   wheel odometry with seeded per-metre drift
``raycast``    casting rays at the static scene plus a small per-instant scene of dynamic objects
``lidar``      the Velodyne VLP-16 model
``camera``     the RGB-D camera model (colour shading, depth, instance ids)
``presets``    the scenarios (experiment-1/2, continuous, walkers, l-corridor, long)
``procedural`` seeded held-out worlds unlike the presets (sensor ``simulated-world``)
``glass``      glass fronts (the LiDAR loses most returns through them) and extra solid boxes
``fastmath``   rotations of tall arrays without BLAS
"""
