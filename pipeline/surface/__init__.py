"""Depth maps to surfaces (seed 004): meshing, mesh files, the preview, surface accuracy."""
