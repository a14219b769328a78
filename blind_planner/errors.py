"""Package exception hierarchy.

Every error raised on purpose by blind_planner derives from :class:`BlindPlannerError`, and its
message names the key, shape or topic at fault so that a user can act on it.
"""

from msg_adapters.errors import MessageError as _AdapterMessageError


class BlindPlannerError(Exception):
    """Base class of every error raised on purpose by blind_planner."""


class ConfigError(BlindPlannerError):
    """A scenario or parameter file is invalid.

    ``key_path`` is the dotted path of the offending entry (e.g. ``partition.h_min``).
    """

    def __init__(self, key_path: str, reason: str):
        self.key_path = key_path
        self.reason = reason
        super().__init__(f"{key_path}: {reason}" if key_path else reason)


class ShapeError(BlindPlannerError, ValueError):
    """An array argument has the wrong shape; the message names the argument and both shapes."""


class MessageError(BlindPlannerError, _AdapterMessageError):
    """A ROS message could not be decoded into a domain object (NaN, wrong frame, wrong schema...).

    ``topic`` names where the message came from when known. It derives from
    :class:`msg_adapters.errors.MessageError`, which is what msg_adapters raises: catch that base
    class wherever a message from msg_adapters or blind_planner may be bad.
    """


class InfeasibleError(BlindPlannerError):
    """An optimisation problem has no feasible point (e.g. a facet is not reachable)."""


class NoProperPolicyError(BlindPlannerError):
    """The stochastic shortest path problem has no proper policy from the queried state."""


class OrchestratorError(BlindPlannerError):
    """A node process failed to start, died, or did not join the ROS graph in time."""


class InvalidModelError(BlindPlannerError, ValueError):
    """An MDP or transition-system description is malformed (probabilities, costs, indices).

    The message names the state / tile and the action at fault.
    """
