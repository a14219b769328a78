"""ROS-free logic of the observation gate: which true poses become measurements.

A pose is *blind* when it lies in any blind box; boxes are closed, so a point on a blind box's
boundary is blind (two touching boxes leave no observed seam between them). Outside every blind box
the pose is forwarded, optionally with seeded Gaussian noise (``noise_std``, m, per axis) and seeded
random drops (``drop_probability``); both apply only in observed regions, and both are off by
default. The random stream is consumed once per call in a fixed order (drop draw, then noise), so a
run is a pure function of the seed and the sequence of poses.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from blind_planner.geometry.boxes import Box


@dataclass(frozen=True)
class GateDecision:
    """``observed``: a measurement is published; ``x_out``: it (None when not); ``dropped``: an
    observed-region pose removed by the random drop (``observed`` is then False)."""

    observed: bool
    x_out: np.ndarray | None
    dropped: bool

    def __iter__(self):
        return iter((self.observed, self.x_out, self.dropped))


class GateCore:
    """Filter true positions ``(n,)`` into measurements; counts forwarded / dropped / noisy / blind."""

    def __init__(self, blind_boxes: Sequence[Box], noise_std: float = 0.0, drop_probability: float = 0.0,
                 seed: int = 0):
        if noise_std < 0 or not np.isfinite(noise_std):
            raise ValueError(f"GateCore: noise_std must be a finite non-negative number, got {noise_std}")
        if not 0.0 <= drop_probability < 1.0:
            raise ValueError(f"GateCore: drop_probability must be in [0, 1), got {drop_probability}")
        self.blind_boxes = list(blind_boxes)
        self.noise_std = float(noise_std)
        self.drop_probability = float(drop_probability)
        self.rng = np.random.default_rng(seed)
        self.forwarded = 0
        self.dropped = 0
        self.noisy = 0
        self.blind = 0

    def is_blind(self, x) -> bool:
        """True when ``x`` lies in any (closed) blind box."""
        return any(box.contains(x) for box in self.blind_boxes)

    def filter(self, x) -> GateDecision:
        """Decide the measurement for true position ``x`` ``(n,)``."""
        x = np.asarray(x, dtype=float).reshape(-1)
        if self.is_blind(x):
            self.blind += 1
            return GateDecision(False, None, False)
        if self.drop_probability > 0.0 and self.rng.random() < self.drop_probability:
            self.dropped += 1
            return GateDecision(False, None, True)
        if self.noise_std > 0.0:
            self.noisy += 1
            x = x + self.rng.normal(0.0, self.noise_std, size=x.shape)
        self.forwarded += 1
        return GateDecision(True, x.copy(), False)

    def counters(self) -> dict[str, int]:
        return {"forwarded": self.forwarded, "dropped": self.dropped, "noisy": self.noisy, "blind": self.blind}
