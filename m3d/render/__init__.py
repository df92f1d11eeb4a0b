"""Rendering: cameras and their sampling, volume renderer, mesh rasterizer, shading."""
