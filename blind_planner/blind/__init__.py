"""Blind tiles (paper §IV-A): the nominal-model volume maximisation and its solvers
(``nominal_model``), exit-facet probabilities (``exit_probability``) and open-loop input schedules
(``schedule``).

Imports ``geometry``, ``models`` and ``errors``.
"""
