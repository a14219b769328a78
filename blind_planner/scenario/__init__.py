"""Scenario files: schema, validation and per-node parameters (``config``), and goals with the step
from which each holds (``goals``).

Imports ``geometry``, ``models`` and ``errors``.
"""
