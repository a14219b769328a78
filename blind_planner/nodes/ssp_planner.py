"""`ssp_planner` node (skeleton: joins the graph, publishes its status; filled in by the closed-loop work)."""

from rclpy.node import Node

from .common import load_scenario_parameter, run_node


class Skeleton(Node):
    def __init__(self):
        super().__init__("ssp_planner")
        self.scenario = load_scenario_parameter(self)


def main(args=None) -> int:
    return run_node(Skeleton, args)


if __name__ == "__main__":
    raise SystemExit(main())
