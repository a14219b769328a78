"""Run outcome of one closed loop."""

import enum


class RunResult(enum.Enum):
    """How a closed-loop run ended; ``metrics.json`` stores ``value``."""

    SUCCEEDED = "succeeded"
    FAILED_NO_POLICY = "failed_no_policy"
    FAILED_LEFT_WORKSPACE = "failed_left_workspace"
    FAILED_NODE_DIED = "failed_node_died"
    FAILED_BLIND_TOO_LONG = "failed_blind_too_long"
    TIMEOUT = "timeout"
    INTERRUPTED = "interrupted"

    @property
    def success(self) -> bool:
        return self is RunResult.SUCCEEDED
