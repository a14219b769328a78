"""Planning over tiles: the sparse MDP (``mdp``), the stochastic transition system and its costs
(``transition_system``, paper §IV-B) and the stochastic shortest path solver (``ssp``, paper §IV-C).

Planner-neutral: imports only ``errors``.
"""
