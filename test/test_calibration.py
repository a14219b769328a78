"""The calibration recorder scores blind-tile traversals of a closed-loop run against the planner."""

import numpy as np

from blind_planner.abstraction.document import Abstraction, BlindAction, Policy, TileInfo
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel
from blind_planner.tools.calibration import BlindExitRecorder, table


def _world():
    m = AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), np.array([1.5, 0.5]))
    act = BlindAction(0, 0, 1.0, m, np.zeros((4, 2)), {0: 0.8, 2: 0.2}, {0: 1.0})
    tiles = {0: TileInfo(0, Box([0, 0], [1, 1]), False), 1: TileInfo(1, Box([1, 0], [2, 1]), True, blind_actions=[act]),
             2: TileInfo(2, Box([1, 1], [2, 2]), False)}
    a = Abstraction(1, 0, tiles, target_tile=0)
    p = Policy(1, 1, 0, 1, {1: (0, 0)}, {0: 0.0, 1: 1.0, 2: 2.0}, [1, 0])
    return a, p


def test_records_intended_and_actual_exits():
    a, p = _world()
    rec = BlindExitRecorder()
    for k, x in enumerate([[1.8, 0.5], [1.5, 0.5], [0.9, 0.5], [1.5, 0.5], [1.5, 1.2]]):
        rec(k, np.array(x), True, a, p)
    assert [(r["tile"], r["intended"], r["actual"]) for r in rec.records] == [(1, 0, 0), (1, 0, 2)]
    assert rec.records[0]["p_rollout"] == 0.8 and rec.records[0]["p_paper"] == 1.0
    text = table([{**r, "start": [0, 0], "hit": r["actual"] == r["intended"]} for r in rec.records])
    assert "observed intended-exit frequency     0.500" in text
