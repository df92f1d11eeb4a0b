"""Geometry: occupancy grid, tetrahedral grid, marching tetrahedra, mesh operations."""
