"""Observation encoders for offline RL: images, point clouds, voxels, Gaussians, plus MLPs."""
