"""Geometry: occupancy grid, tetrahedral grid, marching tetrahedra, the one mesh type (mesh.py),
mesh operations."""
