"""What a run folder shows: the abstraction/policy history (``history``), the paper's Fig. 1
(``figure``, matplotlib), run and folder reports (``report``). Free of rclpy; only ``figure``
imports matplotlib."""
