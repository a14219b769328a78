"""blind_planner: risk-aware planning and control under unknown dynamics with hybrid observations.

Implements (and extends) Zhang & Ornik, "Risk-Aware Motion Planning and Control under Unknown
Dynamics with Hybrid Observations". The algorithm modules are free of rclpy; the ``nodes``
subpackage wraps them in thin ROS 2 nodes.
"""

__version__ = "0.1.0"
