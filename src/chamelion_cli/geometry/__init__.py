"""Geometry on point arrays: rigid transforms, voxels, neighbours, ground, clusters, tracks."""
