"""Geometry of the workspace: axis-aligned boxes, their facets and Kuhn simplices, and the tile partition.

Imports only :mod:`blind_planner.errors` (docs/ARCHITECTURE.md §0).
"""
