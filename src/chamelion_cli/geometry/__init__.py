"""Geometry on point arrays: rigid transforms, voxels, neighbours, range images, the local frame,
ray marching, ground, clusters."""
