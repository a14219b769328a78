"""Tests of blind_planner.geometry.partition against brute-force geometry and hand-built cases."""

import itertools
import json
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blind_planner.errors import BlindPlannerError, ShapeError
from blind_planner.geometry.boxes import Box
from blind_planner.geometry.partition import Partition, entry_facet_index

CASE_WS = Box([-8.0, -8.0], [8.0, 8.0])


def overlap_lengths(a: Box, b: Box) -> np.ndarray:
    return np.minimum(a.hi, b.hi) - np.maximum(a.lo, b.lo)


def assert_covers(p: Partition) -> None:
    """Volumes sum to the workspace's and no two tiles overlap with positive volume (brute force)."""
    boxes = list(p.tiles.values())
    assert sum(b.volume for b in boxes) == pytest.approx(p.workspace.volume, rel=1e-12)
    for a, b in itertools.combinations(boxes, 2):
        assert not np.all(overlap_lengths(a, b) > 1e-12), (a, b)
    for b in boxes:
        assert p.workspace.contains(b.lo) and p.workspace.contains(b.hi)


def brute_neighbors(p: Partition, tid: int, k: int) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Independent adjacency: facet hyperplanes coincide and the other axes overlap positively."""
    axis, side = divmod(k, 2)
    me = p.tiles[tid]
    plane = me.hi[axis] if side else me.lo[axis]
    out = {}
    for oid, other in p.tiles.items():
        if oid == tid:
            continue
        theirs = other.lo[axis] if side else other.hi[axis]
        if abs(theirs - plane) > 1e-12:
            continue
        ov = overlap_lengths(me, other)
        if all(ov[d] > 1e-12 for d in range(p.n) if d != axis):
            lo = np.maximum(me.lo, other.lo)
            hi = np.minimum(me.hi, other.hi)
            lo[axis] = hi[axis] = plane
            out[oid] = (lo, hi)
    return out


def case_partition() -> Partition:
    p = Partition.coarse(CASE_WS, 4.0, blind_boxes=[Box([-2.0, -3.0], [2.0, 2.0])])
    p.refine_regions(p.blind_boxes, 1.0)
    p.refine_segment([-6.5, -6.5], [6.5, 6.5], 1.0)
    p.refine_segment([-6.2, 5.3], [6.5, -6.5], 1.0)
    return p


# ------------------------------------------------------------------------------------- coarse grid
def test_coarse_grid_uniform_and_non_multiple_sides():
    p = Partition.coarse(CASE_WS, 4.0)
    assert len(p) == 16
    assert p.tile_ids() == list(range(16))
    # axis 0 varies fastest
    assert np.allclose(p.tiles[1].lo, [-4.0, -8.0]) and np.allclose(p.tiles[4].lo, [-8.0, -4.0])
    assert_covers(p)

    q = Partition.coarse(Box([0.0, 0.0], [10.0, 3.0]), 4.0)
    sizes = {tuple(np.round(b.size, 9)) for b in q.tiles.values()}
    assert sizes == {(round(10 / 3, 9), 3.0)}  # ceil(10/4) = 3 equal cells, ceil(3/4) = 1 cell
    assert len(q) == 3
    assert_covers(q)


# ------------------------------------------------------------------------------------- refinement
def test_refine_segment_diagonal_2d_exact_count():
    """Segment through grid corners: tiles touching it only at a corner stay coarse."""
    p = Partition.coarse(Box([0.0, 0.0], [8.0, 8.0]), 4.0)
    created = p.refine_segment([0.0, 0.0], [8.0, 8.0], 1.0)
    assert_covers(p)
    sizes = sorted(float(b.size[0]) for b in p.tiles.values())
    # per diagonal coarse cell: 8 unit tiles + 2 off-diagonal 2 m tiles; 2 off-diagonal 4 m tiles untouched
    assert sizes.count(1.0) == 16 and sizes.count(2.0) == 4 and sizes.count(4.0) == 2 and len(p) == 22
    assert 1 in p.tiles and 2 in p.tiles  # the off-diagonal coarse tiles keep their ids
    assert set(created) == set(p.tiles) - {1, 2}


def _crossed_tiles_fine(p: Partition, a, b, h_min: float, n_pts: int = 4001) -> None:
    """Every tile containing a point of the segment (closed boxes, dense sampling) has sides <= h_min."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    pts = a + np.linspace(0.0, 1.0, n_pts)[:, None] * (b - a)
    lo = np.array([t.lo for t in p.tiles.values()])
    hi = np.array([t.hi for t in p.tiles.values()])
    size = hi - lo
    for x in pts:
        inside = np.all((x >= lo - 1e-12) & (x <= hi + 1e-12), axis=1)
        # sampled points lie in the interior of crossed tiles except at isolated face crossings
        strictly = np.all((x > lo + 1e-9) & (x < hi - 1e-9), axis=1)
        assert np.all(size[strictly] <= h_min * (1 + 1e-9))
        assert inside.any()


def test_refine_segment_diagonal_2d_generic():
    p = Partition.coarse(CASE_WS, 4.0)
    a, b = [-6.5, -7.2], [7.3, 5.9]
    p.refine_segment(a, b, 1.0)
    assert_covers(p)
    _crossed_tiles_fine(p, a, b, 1.0)
    # endpoint tiles are final; a far tile is still coarse
    assert np.all(p.tiles[p.locate(a)].size == 1.0) and np.all(p.tiles[p.locate(b)].size == 1.0)
    assert np.all(p.tiles[p.locate([-7.0, 7.0])].size == 4.0)


def test_refine_segment_diagonal_3d():
    ws = Box([0.0, 0.0, 0.0], [4.0, 4.0, 4.0])
    p = Partition.coarse(ws, 2.0)
    a, b = [0.1, 0.2, 0.3], [3.9, 3.7, 3.5]
    created = p.refine_segment(a, b, 1.0)
    assert_covers(p)
    _crossed_tiles_fine(p, a, b, 1.0)
    assert len(created) > 0 and all(np.all(p.tiles[i].size == 1.0) for i in created)
    # a split creates 2^3 children in vertex bit order (child j is upper along axis d iff bit d of j)
    parent = p.parent_of(created[0])
    kids = p.children_of(parent)
    assert len(kids) == 8
    pbox = p.retired_box(parent)
    for j, kid in enumerate(kids):
        if kid in p.tiles:
            bits = np.array([(j >> d) & 1 for d in range(3)])
            assert np.allclose(p.tiles[kid].lo, np.where(bits == 1, pbox.center, pbox.lo))


def test_refine_never_below_h_min_and_degenerate_segment():
    p = Partition.coarse(Box([0.0, 0.0], [6.0, 6.0]), 6.0)
    p.refine_segment([1.0, 1.0], [1.0, 1.0], 1.0)  # a point: refine the tile containing it
    sizes = {float(b.size[0]) for b in p.tiles.values()}
    assert min(sizes) == pytest.approx(0.75)  # 6 -> 3 -> 1.5 -> 0.75: final sides in (h_min/2, h_min]
    assert np.all(p.tiles[p.locate([1.0, 1.0])].size <= 1.0)
    v = p.version
    assert p.refine_segment([1.0, 1.0], [1.0, 1.0], 1.0) == []
    assert p.version == v  # nothing changed
    with pytest.raises(ValueError, match="h_min"):
        p.refine_segment([0, 0], [1, 1], 0.0)
    with pytest.raises(ShapeError, match="x_from"):
        p.refine_segment([0, 0, 0], [1, 1], 1.0)


def test_only_split_axes_longer_than_h_min():
    p = Partition(Box([0.0, 0.0], [4.0, 1.0]))
    p.refine_segment([0.5, 0.5], [3.5, 0.5], 1.0)
    assert len(p) == 4 and all(np.allclose(b.size, 1.0) for b in p.tiles.values())
    assert p.children_of(0) == (1, 2)  # first split halves axis 0 only


def test_reproducible_and_monotone_ids():
    def build():
        p = case_partition()
        p.refine_segment([3.3, 3.3], [-1.0, 6.0], 1.0)
        return p

    p1, p2 = build(), build()
    assert p1.to_dict() == p2.to_dict()
    d = p1.to_dict()
    for s in d["splits"]:
        assert all(c > s["id"] for c in s["children"])
        kids = s["children"]
        assert kids == sorted(kids) and kids == list(range(kids[0], kids[0] + len(kids)))
        vol = Box.from_bounds(s["bounds"]).volume
        child_vol = 0.0
        stack = list(kids)
        while stack:  # children may have been split further: sum live descendants
            c = stack.pop()
            if c in p1.tiles:
                child_vol += p1.tiles[c].volume
            else:
                stack.extend(p1.children_of(c))
        assert child_vol == pytest.approx(vol)
        for c in kids:
            assert p1.parent_of(c) == s["id"]
    assert d["next_id"] > max(p1.tile_ids())
    assert p1.version > 0


# ------------------------------------------------------------------------------------- blind tiles
def test_blind_refinement_and_flags_brute_force():
    blind = [
        Box([-2.0, -2.0], [0.0, 2.0]),  # two boxes sharing the face x1 = 0
        Box([0.0, -2.0], [2.0, 2.0]),
        Box([6.0, -8.0], [8.0, -5.0]),  # on the workspace boundary (corner)
        Box([-5.5, 3.2], [-4.5, 3.7]),  # not aligned with the grid
    ]
    p = Partition.coarse(CASE_WS, 4.0, blind_boxes=blind)
    p.refine_regions(blind, 1.0)
    assert_covers(p)
    for tid, box in p.tiles.items():
        touching = any(np.all(overlap_lengths(box, b) > 0) for b in blind)
        assert p.is_blind(tid) == touching
        if touching:
            assert np.all(box.size <= 1.0)
    blind_set = set(p.blind_ids())
    assert blind_set == {t for t in p.tiles if p.is_blind(t)}
    # 4x4 unit tiles for the first two, 2x3 in the corner, 2 for the thin unaligned box
    assert len(blind_set) == 16 + 6 + 2
    # tiles merely touching a blind box along a face (x1 = 2) or a corner stay observed
    assert not p.is_blind(p.locate([2.5, 0.5]))
    assert not p.is_blind(p.locate([5.5, -4.5]))
    assert not p.is_blind(p.locate([-2.5, 2.5]))
    assert p.is_blind(p.locate([1.9, 1.9])) and p.is_blind(p.locate([-0.1, -1.9]))
    v = p.version
    p.set_blind_boxes([])
    assert p.version == v + 1 and p.blind_ids() == []


def test_blind_flags_follow_later_splits():
    p = Partition.coarse(CASE_WS, 4.0, blind_boxes=[Box([0.2, 0.2], [0.8, 0.8])])
    assert p.blind_ids() == [p.locate([0.5, 0.5])]
    p.refine_segment([-7.0, -7.0], [0.5, 0.5], 1.0)
    blind = p.blind_ids()
    assert blind == [p.locate([0.5, 0.5])] and np.all(p.tiles[blind[0]].size == 1.0)


# ------------------------------------------------------------------------------------- adjacency
def test_adjacency_hand_built_different_sizes():
    p = Partition.coarse(Box([0.0, 0.0], [4.0, 4.0]), 2.0)  # ids 0 (ll), 1 (lr), 2 (ul), 3 (ur)
    p.refine_regions([Box([0.0, 0.0], [1.0, 1.0])], 1.0)  # splits tile 0 into 4, 5, 6, 7
    assert p.children_of(0) == (4, 5, 6, 7)
    # tile 2 = [0,2]x[2,4]: its lower facet (k = 2) sees the two unit tiles 6 = [0,1]x[1,2], 7 = [1,2]x[1,2]
    nbs = p.neighbors(2, 2)
    assert [nb.tile_id for nb in nbs] == [6, 7]
    assert np.allclose(nbs[0].overlap_lo, [0, 2]) and np.allclose(nbs[0].overlap_hi, [1, 2])
    assert np.allclose(nbs[1].overlap_lo, [1, 2]) and np.allclose(nbs[1].overlap_hi, [2, 2])
    # and back: tile 7's upper facet (k = 3) sees tile 2 on [1, 2] x {2}
    back = p.neighbors(7, 3)
    assert [nb.tile_id for nb in back] == [2]
    assert np.allclose(back[0].overlap_lo, [1, 2]) and np.allclose(back[0].overlap_hi, [2, 2])
    # tile 5 = [1,2]x[0,1] right facet sees tile 1 = [2,4]x[0,2] on {2} x [0, 1]
    r = p.neighbors(5, 1)
    assert [nb.tile_id for nb in r] == [1] and np.allclose(r[0].overlap_hi, [2, 1])
    # tile 1's left facet sees 5 and 7
    assert [nb.tile_id for nb in p.neighbors(1, 0)] == [5, 7]
    # corner-only contact (tile 7 and tile 3 meet at (2, 2)) is not adjacency
    assert all(nb.tile_id != 3 for k in range(4) for nb in p.neighbors(7, k))
    # boundary facets
    assert p.neighbors(4, 0) == [] and p.facet_on_boundary(4, 0) and p.facet_on_boundary(4, 2)
    assert not p.facet_on_boundary(4, 1)
    assert entry_facet_index(2) == 3 and entry_facet_index(3) == 2 and p.entry_facet_index(0) == 1
    with pytest.raises(ValueError, match="facet_k"):
        p.neighbors(2, 4)
    with pytest.raises(KeyError, match="0"):
        p.neighbors(0, 1)  # retired id


def _assert_adjacency_matches_brute_force(p: Partition) -> None:
    for tid in p.tiles:
        for k in range(2 * p.n):
            got = {nb.tile_id: (nb.overlap_lo, nb.overlap_hi) for nb in p.neighbors(tid, k)}
            want = brute_neighbors(p, tid, k)
            assert set(got) == set(want), (tid, k)
            for oid in got:
                assert np.allclose(got[oid][0], want[oid][0]) and np.allclose(got[oid][1], want[oid][1])
                back = {nb.tile_id for nb in p.neighbors(oid, entry_facet_index(k))}
                assert tid in back  # symmetry
            assert (not got) == p.facet_on_boundary(tid, k)
            # shared parts tile the facet: their (n-1)-volumes sum to the facet's unless on the boundary
            if got:
                axis = k // 2
                fac = np.prod(np.delete(p.tiles[tid].size, axis))
                tot = sum(np.prod(np.delete(hi - lo, axis)) for lo, hi in got.values())
                assert tot == pytest.approx(fac)


def test_adjacency_case_study_matches_brute_force():
    _assert_adjacency_matches_brute_force(case_partition())


def test_adjacency_3d_matches_brute_force():
    p = Partition.coarse(Box([0.0, 0.0, 0.0], [4.0, 4.0, 2.0]), 2.0)
    p.refine_segment([0.2, 0.3, 0.4], [3.1, 1.7, 1.9], 0.5)
    assert_covers(p)
    _assert_adjacency_matches_brute_force(p)


@settings(max_examples=15, deadline=None)
@given(st.lists(st.tuples(st.floats(-7.9, 7.9), st.floats(-7.9, 7.9), st.floats(-7.9, 7.9),
                          st.floats(-7.9, 7.9)), min_size=1, max_size=3))
def test_random_refinements_keep_invariants(segments):
    p = Partition.coarse(CASE_WS, 4.0)
    for a1, a2, b1, b2 in segments:
        p.refine_segment([a1, a2], [b1, b2], 1.0)
    assert_covers(p)
    _assert_adjacency_matches_brute_force(p)


def test_case_study_build_and_adjacency_fast():
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        p = case_partition()
        for tid in p.tiles:
            for k in range(4):
                p.neighbors(tid, k)
        best = min(best, time.perf_counter() - t0)
    assert best < 0.05, f"case-study partition + adjacency took {best * 1e3:.1f} ms"


# ------------------------------------------------------------------------------------- locate
def test_locate_tie_breaks_and_outside():
    p = Partition.coarse(Box([0.0, 0.0], [4.0, 4.0]), 2.0)  # 0 ll, 1 lr, 2 ul, 3 ur
    assert p.locate([2.0, 1.0]) == 1  # shared face: the tile whose [lo, hi) contains x
    assert p.locate([1.0, 2.0]) == 2
    assert p.locate([2.0, 2.0]) == 3
    assert p.locate([0.0, 0.0]) == 0
    assert p.locate([4.0, 1.0]) == 1  # upper workspace boundary is closed
    assert p.locate([4.0, 4.0]) == 3
    assert p.locate([1.0, 4.0]) == 2
    with pytest.raises(ValueError, match=r"4\.5") as exc:
        p.locate([4.5, 1.0])
    assert not isinstance(exc.value, BlindPlannerError)
    with pytest.raises(ValueError, match="outside"):
        p.locate([-1e-9, 1.0])
    with pytest.raises(ShapeError):
        p.locate([1.0, 1.0, 1.0])


def test_locate_many_matches_locate_and_brute_force():
    p = case_partition()
    rng = np.random.default_rng(3)
    X = np.vstack([rng.uniform(-8, 8, (300, 2)), rng.integers(-8, 9, (100, 2)).astype(float)])
    ids = p.locate_many(X)
    assert ids.dtype.kind == "i" and ids.shape == (400,)
    for x, i in zip(X, ids):
        assert p.locate(x) == i
        box = p.tiles[int(i)]
        top = np.isclose(box.hi, 8.0)
        assert np.all(x >= box.lo) and np.all((x < box.hi) | (top & (x <= box.hi)))
    with pytest.raises(ValueError, match=r"X\[1\]"):
        p.locate_many([[0.0, 0.0], [9.0, 0.0]])


# ------------------------------------------------------------------------------------- serialisation
def test_to_dict_round_trip():
    p = case_partition()
    d = json.loads(json.dumps(p.to_dict()))
    q = Partition.from_dict(d)
    assert q.to_dict() == p.to_dict()
    assert q.version == p.version and len(q) == len(p)
    for tid in p.tiles:
        assert np.array_equal(q.tiles[tid].lo, p.tiles[tid].lo) and np.array_equal(q.tiles[tid].hi, p.tiles[tid].hi)
        assert q.is_blind(tid) == p.is_blind(tid) and q.parent_of(tid) == p.parent_of(tid)
        for k in range(4):
            assert [nb.tile_id for nb in q.neighbors(tid, k)] == [nb.tile_id for nb in p.neighbors(tid, k)]
    # both continue identically
    assert p.refine_segment([6.5, 6.5], [-6.5, 6.5], 1.0) == q.refine_segment([6.5, 6.5], [-6.5, 6.5], 1.0)
    assert q.to_dict() == p.to_dict()


def test_from_dict_rejects_bad_input():
    d = case_partition().to_dict()
    with pytest.raises(ValueError, match="schema"):
        Partition.from_dict({**d, "schema": "other/9"})
    with pytest.raises(ValueError, match="volumes"):
        Partition.from_dict({**d, "tiles": d["tiles"][1:]})
    with pytest.raises(ValueError, match="malformed"):
        Partition.from_dict({k: v for k, v in d.items() if k != "next_id"})
