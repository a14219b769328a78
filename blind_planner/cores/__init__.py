"""The per-step logic of each node, free of rclpy: simulator, observation gate, identification,
planner and controller cores, and the helpers only they use (blind-route schedules, dead reckoning
over pose dropouts, the lockstep step joiner).

Imports every algorithm subpackage; never ``nodes`` or ``run``.
"""
