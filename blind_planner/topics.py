"""Topic names of the system (docs/ARCHITECTURE.md §2), free of rclpy.

Relative names, so ``-r __ns:=/uav1`` pushes the whole system into a namespace. The QoS profiles
that go with them are in :mod:`blind_planner.nodes.common` (they need rclpy).
"""

CLOCK = "/clock"
GROUND_TRUTH_POSE = "ground_truth/pose"
GROUND_TRUTH_ODOM = "ground_truth/odom"
POSE = "pose"
CMD_VEL = "cmd_vel"
APPLIED_CMD = "blind_planner/applied_cmd"
GOAL_POSE = "goal_pose"
PLAN = "plan"
ABSTRACTION = "blind_planner/abstraction"
POLICY = "blind_planner/policy"
MARKERS = "blind_planner/markers"
VEHICLE_MARKER = "blind_planner/vehicle_marker"   # the run monitor's (visualization_msgs/Marker)
STATUS = "blind_planner/status"
GATE_TICK = "blind_planner/gate_tick"
IDENTIFICATION_TICK = "blind_planner/identification_tick"
PLANNER_TICK = "blind_planner/planner_tick"
CONTROLLER_STATE = "blind_planner/controller_state"
