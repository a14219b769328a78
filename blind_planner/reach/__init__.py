"""Facet reachability of observed tiles: certified / excluded facets under an identified model
(``facet``, paper eqs. reachOriginal1-4), predicted reachability of unvisited tiles from Lipschitz
bounds (``predicted``), and the tile graph's edge weights (``edge_weights``, paper §III-C).

Imports ``geometry``, ``models`` and ``errors``.
"""
