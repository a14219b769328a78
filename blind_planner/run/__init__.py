"""Running the system: the orchestrator and its processes, the run monitor and the rclpy-free run
bookkeeping (``tracker``), recording, progress, the in-process loop, run results, ROS environment
isolation and the topic inspector.

May import rclpy (``orchestrator``, ``monitor``, ``topics_cli``, ``floor_relay``: the messaging floor's
relays, tools/messaging_floor.py); ``in_process``, ``tracker``,
``recording``, ``results``, ``progress``, ``ros_env`` and ``processes`` do not.
"""
