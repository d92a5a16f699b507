"""Geometry: projection, bounds, meshes."""
