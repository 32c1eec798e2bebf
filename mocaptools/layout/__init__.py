"""Marker layouts: where to glue the markers (paper §5–6 and beyond)."""

from .core import EXPRESSION, STABILISATION, Layout, Marker, vertex_markers, vertex_triangles

__all__ = ["EXPRESSION", "STABILISATION", "Layout", "Marker", "vertex_markers", "vertex_triangles"]
