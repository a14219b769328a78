"""run_node: an exception racing the shutdown (before or after it) is a clean stop (exit 0);
one while running is not."""

import pytest

pytestmark = pytest.mark.ros


def _node_raising(after_shutdown: bool, shutdown_delay_s: float | None = None):
    import threading

    import rclpy
    from rclpy.node import Node

    class Raising(Node):
        def __init__(self) -> None:
            super().__init__("raising_node")
            self.create_timer(0.01, self._tick)

        def _tick(self) -> None:
            if after_shutdown:
                rclpy.shutdown()  # what SIGINT/SIGTERM do through rclpy's signal handlers
            elif shutdown_delay_s is not None:
                # rclpy's signal thread shuts the context down after the interrupted callback raised
                threading.Timer(shutdown_delay_s, rclpy.shutdown).start()
            raise RuntimeError("Unable to convert call argument '0' to Python object")

    return Raising


def test_an_error_racing_the_shutdown_exits_cleanly():
    from blind_planner.nodes.common import run_node

    assert run_node(_node_raising(after_shutdown=True), args=[]) == 0


def test_an_error_before_a_racing_shutdown_exits_cleanly():
    from blind_planner.nodes.common import run_node

    assert run_node(_node_raising(after_shutdown=False, shutdown_delay_s=0.3), args=[]) == 0


def test_an_error_while_running_is_not_hidden():
    from blind_planner.nodes.common import run_node

    with pytest.raises(RuntimeError, match="Unable to convert"):
        run_node(_node_raising(after_shutdown=False), args=[])
