"""The one error msg_adapters raises on purpose for a bad message (no blind_planner import).

``blind_planner.errors.MessageError`` derives from this class, so ``except`` on this class catches
what either package raises for a bad message.
"""


class MessageError(ValueError):
    """A ROS message could not be decoded (NaN, wrong frame, bad JSON, wrong schema...).

    ``topic`` names where the message came from when known; ``reason`` says what is wrong with it.
    """

    def __init__(self, reason: str, topic: str = ""):
        self.topic = topic
        self.reason = reason
        super().__init__(f"[{topic}] {reason}" if topic else reason)

    def __reduce__(self):
        return type(self), (self.reason, self.topic)
