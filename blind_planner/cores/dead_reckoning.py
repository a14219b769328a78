"""Short pose dropouts in observed tiles, told apart from sight loss (``control.max_dropout_steps``).

A missing pose is a *dropout* when

* at most ``max_dropout_steps`` consecutive poses are missing (this one included),
* the last measured pose lies in a tile that is not blind, and
* the dead-reckoned position lies in a tile that is not blind (inside the workspace).

Anything else is sight loss, handled as before (paper §IV-C open loop); once a gap is sight loss it
stays so until the next pose. With ``max_dropout_steps = 0`` every missing pose is sight loss.

Dead reckoning uses only what the planner side knows: the last measured pose, the commands applied
since, and the identified affine model (paper eq. approximateDynamics) of the last measured tile in
the abstraction current at that pose, one Euler step per period,
``x_{k+1} = x_k + dt (A (x_k - x_ref) + B u_k + c)`` — the prediction the controller already makes
at the first blind step. A tile without an identified model (still identifying) gives no
prediction: the last measured pose is kept.

The identification and controller cores each own one tracker and feed it the same data (the same
abstraction version and the same commands under the lockstep protocol), so they agree on every
decision.
"""

from __future__ import annotations

import numpy as np

from blind_planner.abstraction.document import Abstraction
from blind_planner.models.affine import AffineModel


class DropoutTracker:
    """Per-step dropout / sight-loss decision and dead reckoning over a gap of missing poses."""

    def __init__(self, max_steps: int, dt: float):
        if int(max_steps) < 0:
            raise ValueError(f"DropoutTracker: max_steps must be >= 0, got {max_steps}")
        self.max_steps = int(max_steps)
        self.dt = float(dt)
        self.abstraction: Abstraction | None = None   # the abstraction at the last measured pose
        self.tile: int | None = None                   # its tile (None: outside every tile)
        self.tile_blind = False
        self.model: AffineModel | None = None          # the tile's identified model, if any
        self.state: np.ndarray | None = None           # dead-reckoned state at the last step
        self.gap = 0                                    # consecutive missing poses so far
        self.lost = False                               # this gap is sight loss

    @property
    def in_dropout(self) -> bool:
        """True while the current gap is a dropout (not sight loss)."""
        return self.gap > 0 and not self.lost

    def observed(self, x, abstraction: Abstraction | None) -> int:
        """Record a measured pose ``x`` ``(n,)`` and the abstraction current with it.

        Returns the length of the dropout that this pose ends (0 when there was none, or when the
        gap had become sight loss).
        """
        ended = self.gap if self.in_dropout else 0
        self.gap, self.lost = 0, False
        self.state = np.asarray(x, dtype=float).copy()
        self.abstraction = abstraction
        self.tile = abstraction.locate(self.state) if abstraction is not None else None
        info = abstraction.tiles.get(self.tile) if self.tile is not None else None
        self.tile_blind = bool(info.blind) if info is not None else False
        self.model = info.model if info is not None else None
        return ended

    def skipped(self, steps: int) -> None:
        """``steps`` steps passed that this tracker never saw (given up as lost in real time): the state
        cannot be dead-reckoned across them, so until the next pose a missing one is sight loss."""
        self.gap += int(steps)
        self.lost = True

    def missing(self, u_prev) -> bool:
        """A missing pose; ``u_prev`` ``(m,)`` is the command applied over the previous period.

        Returns True for a dropout (then :attr:`state` is advanced to this step's prediction), False
        for sight loss (then :attr:`state` is left at the previous step's state, so the blind logic
        can predict from there).
        """
        self.gap += 1
        if self.lost:
            return False
        if (self.gap > self.max_steps or self.state is None or self.abstraction is None or self.tile is None
                or self.tile_blind or u_prev is None):
            self.lost = True
            return False
        pred = self.state
        if self.model is not None:
            pred = pred + self.dt * self.model.velocity(pred, np.asarray(u_prev, dtype=float))
        tile = self.abstraction.locate(pred)
        if tile is None or self.abstraction.tiles[tile].blind:
            self.lost = True
            return False
        self.state = pred
        return True


__all__ = ["DropoutTracker"]
