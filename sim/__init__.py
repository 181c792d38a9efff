"""The simulated world: fleet kinematics, camera model, trajectories, detections, scenarios."""
