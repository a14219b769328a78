"""Box partition of the workspace into tiles, refined on demand (paper §III-B, §IV-B).

A :class:`Partition` is a set of axis-aligned box tiles that cover a workspace box with no
positive-volume overlap. It starts from a uniform coarse grid and is only ever refined (never
coarsened): a split retires the parent tile and creates its children.

Conventions:

* Tile ids are integers from a monotone counter. A split retires the parent id and gives the
  children fresh ids in *vertex bit order* (child ``j`` takes the upper half along split axis
  ``d`` iff bit ``d`` of ``j`` is set, as for :attr:`Box.vertices`). Tiles selected for splitting
  in one pass are split in ascending id order, so the same sequence of calls always produces the
  same ids (reproducible across nodes).
* Coarse-grid ids are assigned with axis 0 varying fastest.
* A tile is *blind* iff it has positive-volume overlap with a blind box. The paper (§IV-B)
  writes ``v ∩ S_b ≠ ∅``; with closed boxes that would also mark tiles that merely touch a blind
  box along a face or a corner, although every interior point of such a tile is observed. We
  require positive volume so those tiles stay observed.
* Facets follow :mod:`blind_planner.geometry.boxes`: ``k = 2*axis + side``.
* Coordinates are floats; shared faces are produced by copying or by the same midpoint
  computation, and every coordinate comparison uses the tolerance ``tol = 1e-9 * max side of the
  workspace``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from types import MappingProxyType
from typing import NamedTuple

import numpy as np

from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box

SCHEMA = "blind_planner.geometry.partition/1"

#: Relative slack in "side <= h_min": a tile whose every side is <= h_min * (1 + H_MIN_RTOL) is final.
H_MIN_RTOL = 1e-9


class Neighbor(NamedTuple):
    """A tile across a facet and the shared part of that facet.

    ``overlap_lo``/``overlap_hi`` are ``(n,)``: a degenerate box on the facet's hyperplane (the
    facet axis has ``lo == hi``) with positive (n-1)-volume.
    """

    tile_id: int
    overlap_lo: np.ndarray
    overlap_hi: np.ndarray


def entry_facet_index(k: int) -> int:
    """The neighbour's facet that faces back across facet ``k`` (same axis, opposite side)."""
    return k ^ 1


class Partition:
    """Tiles covering ``workspace`` with stable ids, parent/children maps and blind flags."""

    def __init__(self, workspace: Box, blind_boxes: Sequence[Box] = ()):
        self.workspace = workspace
        self.n = workspace.n
        self.tol = 1e-9 * float(np.max(workspace.size))
        self._tiles: dict[int, Box] = {}
        self._parent: dict[int, int] = {}
        self._children: dict[int, tuple[int, ...]] = {}
        self._retired: dict[int, Box] = {}
        self._split_order: list[int] = []
        self._blind_boxes: tuple[Box, ...] = ()
        self._blind: set[int] = set()
        self._next_id = 0
        self.version = 0
        self._cache_version = -1
        self._ids = np.zeros(0, dtype=np.int64)
        self._lo = np.zeros((0, self.n))
        self._hi = np.zeros((0, self.n))
        self._adjacency: dict[tuple[int, int], list[Neighbor]] = {}
        self._adjacency_built = False
        self._new_tile(workspace)
        self._set_blind(blind_boxes)

    # ------------------------------------------------------------------ construction
    @classmethod
    def coarse(cls, workspace: Box, coarse_size: float, blind_boxes: Sequence[Box] = ()) -> Partition:
        """Uniform grid of ``ceil(side / coarse_size)`` equal cells per axis (cells <= coarse_size)."""
        if not coarse_size > 0:
            raise ValueError(f"Partition.coarse: coarse_size must be > 0, got {coarse_size}")
        p = cls(workspace)  # its single tile is replaced by the grid below
        p._tiles.clear()
        p._next_id = 0
        counts = [max(1, math.ceil(s / coarse_size - H_MIN_RTOL)) for s in workspace.size]
        edges = []
        for d, cnt in enumerate(counts):
            e = workspace.lo[d] + workspace.size[d] * np.arange(cnt + 1) / cnt
            e[0], e[-1] = workspace.lo[d], workspace.hi[d]
            edges.append(e)
        # axis 0 varies fastest: iterate over reversed-axis ndindex
        for idx_rev in np.ndindex(*reversed(counts)):
            idx = idx_rev[::-1]
            lo = np.array([edges[d][i] for d, i in enumerate(idx)])
            hi = np.array([edges[d][i + 1] for d, i in enumerate(idx)])
            p._new_tile(Box(lo, hi))
        p._set_blind(blind_boxes)
        p.version = 0
        return p

    def _new_tile(self, box: Box) -> int:
        tid = self._next_id
        self._next_id += 1
        self._tiles[tid] = box
        return tid

    # ------------------------------------------------------------------ read access
    @property
    def tiles(self) -> MappingProxyType:
        """Live tiles ``{id: Box}`` (read-only view)."""
        return MappingProxyType(self._tiles)

    def tile_ids(self) -> list[int]:
        """Live tile ids in ascending order."""
        return sorted(self._tiles)

    def __len__(self) -> int:
        return len(self._tiles)

    def __contains__(self, tile_id: int) -> bool:
        return tile_id in self._tiles

    def box(self, tile_id: int) -> Box:
        """The box of a live tile."""
        try:
            return self._tiles[tile_id]
        except KeyError:
            raise KeyError(f"Partition: no live tile with id {tile_id}") from None

    def parent_of(self, tile_id: int) -> int | None:
        """Id of the tile that was split to create ``tile_id`` (None for coarse tiles)."""
        return self._parent.get(tile_id)

    def children_of(self, tile_id: int) -> tuple[int, ...]:
        """Ids created by splitting ``tile_id`` (empty if it was never split)."""
        return self._children.get(tile_id, ())

    def retired_box(self, tile_id: int) -> Box:
        """The box a split tile had before it was retired."""
        try:
            return self._retired[tile_id]
        except KeyError:
            raise KeyError(f"Partition: no retired tile with id {tile_id}") from None

    @property
    def blind_boxes(self) -> tuple[Box, ...]:
        return self._blind_boxes

    # ------------------------------------------------------------------ blind region
    def set_blind_boxes(self, boxes: Sequence[Box]) -> None:
        """Declare the blind region S_b (a union of boxes) and recompute every tile's flag."""
        self._set_blind(boxes)
        self.version += 1

    def _set_blind(self, boxes: Sequence[Box]) -> None:
        boxes = tuple(boxes)
        for b in boxes:
            if b.n != self.n:
                raise ShapeError(f"Partition: blind box has dimension {b.n}, workspace has {self.n}")
        self._blind_boxes = boxes
        self._blind = set(self.blind_ids(boxes))

    def _overlaps(self, tile: Box, boxes: Iterable[Box]) -> bool:
        return any(
            bool(np.all(np.minimum(tile.hi, b.hi) - np.maximum(tile.lo, b.lo) > self.tol)) for b in boxes
        )

    def blind_ids(self, boxes: Sequence[Box] | None = None) -> list[int]:
        """Live tiles with positive-volume overlap with any of ``boxes`` (default: the blind boxes)."""
        boxes = self._blind_boxes if boxes is None else tuple(boxes)
        return [tid for tid in sorted(self._tiles) if self._overlaps(self._tiles[tid], boxes)]

    def is_blind(self, tile_id: int) -> bool:
        """True iff the tile overlaps S_b with positive volume (paper §IV-B, V_blind)."""
        self.box(tile_id)
        return tile_id in self._blind

    # ------------------------------------------------------------------ refinement
    def _is_final(self, box: Box, h_min: float) -> bool:
        return bool(np.all(box.size <= h_min * (1.0 + H_MIN_RTOL)))

    def _split(self, tile_id: int, h_min: float) -> list[int]:
        """Halve ``tile_id`` along every axis whose side exceeds ``h_min`` (2^n children for cubes)."""
        box = self._tiles.pop(tile_id)
        axes = [d for d in range(self.n) if box.size[d] > h_min * (1.0 + H_MIN_RTOL)]
        mid = 0.5 * (box.lo + box.hi)
        created = []
        for j in range(2 ** len(axes)):
            lo, hi = box.lo.copy(), box.hi.copy()
            for b, d in enumerate(axes):
                if (j >> b) & 1:
                    lo[d] = mid[d]
                else:
                    hi[d] = mid[d]
            cid = self._new_tile(Box(lo, hi))
            self._parent[cid] = tile_id
            if self._overlaps(self._tiles[cid], self._blind_boxes):
                self._blind.add(cid)
            created.append(cid)
        self._children[tile_id] = tuple(created)
        self._retired[tile_id] = box
        self._split_order.append(tile_id)
        self._blind.discard(tile_id)
        return created

    def _refine_until(self, selector, h_min: float) -> list[int]:
        """Split, pass after pass, every live non-final tile that ``selector(ids, lo, hi)`` marks."""
        if not h_min > 0:
            raise ValueError(f"Partition: h_min must be > 0, got {h_min}")
        created: list[int] = []
        while True:
            ids, lo, hi = self._arrays()
            mark = selector(ids, lo, hi) & np.any(hi - lo > h_min * (1.0 + H_MIN_RTOL), axis=1)
            todo = sorted(int(i) for i in ids[mark])
            if not todo:
                break
            for tid in todo:
                created.extend(self._split(tid, h_min))
            self.version += 1
        return sorted(set(created) & set(self._tiles))

    def refine_segment(self, x_from, x_to, h_min: float) -> list[int]:
        """Refine every tile crossed by the segment ``x_from -> x_to`` down to side ``<= h_min`` (§III-B).

        A tile is *crossed* when the segment meets it along a positive length (so a segment through
        a grid corner does not refine the tiles that only touch it there), and the tiles containing
        the two endpoints (:meth:`locate`) are always crossed. Tiles are split along every axis whose
        side exceeds ``h_min`` (2^n equal children for cubes), recursively; a tile whose every side is
        ``<= h_min * (1 + 1e-9)`` is final. Sides end in ``(h_min/2, h_min]``. Returns the ids of the
        created tiles that are still live.
        """
        a = self._point(x_from, "x_from")
        b = self._point(x_to, "x_to")

        def crossed(ids: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
            return self._segment_hits(a, b, ids, lo, hi)

        return self._refine_until(crossed, h_min)

    def _segment_hits(
        self, a: np.ndarray, b: np.ndarray, ids: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> np.ndarray:
        d = b - a
        length = float(np.linalg.norm(d))
        t0 = np.zeros(lo.shape[0])
        t1 = np.ones(lo.shape[0])
        ok = np.ones(lo.shape[0], dtype=bool)
        for ax in range(self.n):
            if abs(d[ax]) <= 1e-15 * max(1.0, length):
                ok &= (a[ax] >= lo[:, ax] - self.tol) & (a[ax] <= hi[:, ax] + self.tol)
                continue
            ta = (lo[:, ax] - a[ax]) / d[ax]
            tb = (hi[:, ax] - a[ax]) / d[ax]
            t0 = np.maximum(t0, np.minimum(ta, tb))
            t1 = np.minimum(t1, np.maximum(ta, tb))
        hits = ok & ((t1 - t0) * length > self.tol)
        for x in (a, b):
            hits |= ids == self._locate_in(x, lo, hi, ids)
        return hits

    def refine_regions(self, boxes: Sequence[Box], h_min: float) -> list[int]:
        """Refine every tile with positive-volume overlap with any of ``boxes`` to side ``<= h_min`` (§IV-B)."""
        boxes = tuple(boxes)
        if not boxes:
            return []
        blo = np.stack([b.lo for b in boxes])
        bhi = np.stack([b.hi for b in boxes])

        def touching(ids: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
            ov = np.minimum(hi[:, None, :], bhi[None]) - np.maximum(lo[:, None, :], blo[None])
            return np.any(np.all(ov > self.tol, axis=2), axis=1)

        return self._refine_until(touching, h_min)

    # ------------------------------------------------------------------ vectorised caches
    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ids (N,), lo (N, n), hi (N, n))`` of live tiles in ascending id order (cached per version)."""
        if self._cache_version != self.version or self._ids.shape[0] != len(self._tiles):
            ids = sorted(self._tiles)
            self._ids = np.array(ids, dtype=np.int64)
            self._lo = np.array([self._tiles[i].lo for i in ids]).reshape(len(ids), self.n)
            self._hi = np.array([self._tiles[i].hi for i in ids]).reshape(len(ids), self.n)
            self._adjacency = {}
            self._adjacency_built = False
            self._cache_version = self.version
        return self._ids, self._lo, self._hi

    # ------------------------------------------------------------------ point location
    def _point(self, x, name: str) -> np.ndarray:
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (self.n,):
            raise ShapeError(f"Partition: {name} must have shape ({self.n},), got {x.shape}")
        return x

    def _locate_in(self, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, ids: np.ndarray) -> int:
        at_top = np.abs(hi - self.workspace.hi) <= self.tol
        inside = np.all((x >= lo) & ((x < hi) | (at_top & (x <= hi))), axis=1)
        hit = np.flatnonzero(inside)
        return int(ids[hit[0]]) if hit.size else -1

    def locate(self, x) -> int:
        """Id of the tile containing ``x`` ``(n,)``.

        Tie-break on shared faces: the tile whose half-open box ``[lo, hi)`` contains ``x``; at the
        workspace's upper boundary the box is closed there. Raises ValueError if ``x`` is outside.
        """
        x = self._point(x, "x")
        ids, lo, hi = self._arrays()
        tid = self._locate_in(x, lo, hi, ids)
        if tid < 0:
            raise ValueError(f"Partition.locate: x={x.tolist()} is outside the workspace {self.workspace.bounds()}")
        return tid

    def locate_many(self, X) -> np.ndarray:
        """Vectorised :meth:`locate` for ``X`` ``(P, n)`` -> ``(P,)`` int ids (ValueError if any is outside)."""
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.n:
            raise ShapeError(f"Partition.locate_many: X must have shape (P, {self.n}), got {X.shape}")
        ids, lo, hi = self._arrays()
        at_top = np.abs(hi - self.workspace.hi) <= self.tol  # (N, n)
        Xe = X[:, None, :]
        inside = np.all((Xe >= lo[None]) & ((Xe < hi[None]) | (at_top[None] & (Xe <= hi[None]))), axis=2)
        found = inside.any(axis=1)
        if not np.all(found):
            bad = int(np.flatnonzero(~found)[0])
            raise ValueError(
                f"Partition.locate_many: X[{bad}]={X[bad].tolist()} is outside the workspace "
                f"{self.workspace.bounds()}"
            )
        return ids[np.argmax(inside, axis=1)]

    # ------------------------------------------------------------------ adjacency
    def _build_adjacency(self) -> None:
        ids, lo, hi = self._arrays()
        if getattr(self, "_adjacency_built", False):
            return
        adj: dict[tuple[int, int], list[Neighbor]] = {}
        N = ids.shape[0]
        block = 512
        for start in range(0, N, block):
            sl = slice(start, min(N, start + block))
            olo = np.maximum(lo[sl, None, :], lo[None])  # (b, N, n)
            ohi = np.minimum(hi[sl, None, :], hi[None])
            pos = ohi - olo > self.tol  # positive overlap per axis
            npos = pos.sum(axis=2)
            for ax in range(self.n):
                # tile i's upper facet on axis ax meets tile j's lower facet
                touch = np.abs(hi[sl, None, ax] - lo[None, :, ax]) <= self.tol
                others = (npos - pos[:, :, ax]) == self.n - 1
                ii, jj = np.nonzero(touch & others)
                for i, j in zip(ii, jj):
                    gi, gj = start + int(i), int(j)
                    o_lo, o_hi = olo[i, j].copy(), ohi[i, j].copy()
                    o_lo[ax] = o_hi[ax] = hi[gi, ax]
                    ti, tj = int(ids[gi]), int(ids[gj])
                    adj.setdefault((ti, 2 * ax + 1), []).append(Neighbor(tj, o_lo, o_hi))
                    adj.setdefault((tj, 2 * ax), []).append(Neighbor(ti, o_lo.copy(), o_hi.copy()))
        for key in adj:
            adj[key].sort(key=lambda nb: nb.tile_id)
        self._adjacency = adj
        self._adjacency_built = True

    def neighbors(self, tile_id: int, facet_k: int) -> list[Neighbor]:
        """Tiles sharing a positive-(n-1)-volume part of facet ``facet_k`` of ``tile_id``, by ascending id.

        Neighbours may be larger or smaller than the tile. An empty list means the facet lies on the
        workspace boundary.
        """
        self.box(tile_id)
        if not 0 <= facet_k < 2 * self.n:
            raise ValueError(f"Partition.neighbors: facet_k must be in [0, {2 * self.n}), got {facet_k}")
        self._build_adjacency()
        return list(self._adjacency.get((tile_id, facet_k), ()))

    def facet_on_boundary(self, tile_id: int, k: int) -> bool:
        """True iff facet ``k`` of the tile lies on the workspace boundary."""
        box = self.box(tile_id)
        ax, side = divmod(k, 2)
        if side:
            return bool(abs(box.hi[ax] - self.workspace.hi[ax]) <= self.tol)
        return bool(abs(box.lo[ax] - self.workspace.lo[ax]) <= self.tol)

    entry_facet_index = staticmethod(entry_facet_index)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """JSON-ready description: live tiles (id, bounds, blind), split history, counters."""
        return {
            "schema": SCHEMA,
            "version": self.version,
            "next_id": self._next_id,
            "workspace": self.workspace.bounds(),
            "blind_boxes": [b.bounds() for b in self._blind_boxes],
            "tiles": [
                {"id": tid, "bounds": self._tiles[tid].bounds(), "blind": tid in self._blind}
                for tid in sorted(self._tiles)
            ],
            "splits": [
                {"id": pid, "bounds": self._retired[pid].bounds(), "children": list(self._children[pid])}
                for pid in self._split_order
            ],
        }

    @classmethod
    def from_dict(cls, d: dict) -> Partition:
        """Rebuild a partition exactly from :meth:`to_dict` output (blind flags are taken as published)."""
        if not isinstance(d, dict) or d.get("schema") != SCHEMA:
            got = d.get("schema") if isinstance(d, dict) else type(d).__name__
            raise ValueError(f"Partition.from_dict: expected schema {SCHEMA!r}, got {got!r}")
        try:
            ws = Box.from_bounds(d["workspace"])
            p = cls(ws)
            p._tiles = {int(t["id"]): Box.from_bounds(t["bounds"]) for t in d["tiles"]}
            p._blind = {int(t["id"]) for t in d["tiles"] if bool(t["blind"])}
            p._blind_boxes = tuple(Box.from_bounds(b) for b in d.get("blind_boxes", []))
            p._split_order = []
            for s in d.get("splits", []):
                pid = int(s["id"])
                kids = tuple(int(c) for c in s["children"])
                p._retired[pid] = Box.from_bounds(s["bounds"])
                p._children[pid] = kids
                p._split_order.append(pid)
                for c in kids:
                    p._parent[c] = pid
            p._next_id = int(d["next_id"])
            p.version = int(d["version"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"Partition.from_dict: malformed partition description ({exc!r})") from None
        if p._tiles and max(p._tiles) >= p._next_id:
            raise ValueError("Partition.from_dict: next_id must exceed every tile id")
        if any(b.n != ws.n for b in p._tiles.values()):
            raise ShapeError(f"Partition.from_dict: every tile must have dimension {ws.n}")
        total = sum(b.volume for b in p._tiles.values())
        if abs(total - ws.volume) > 1e-9 * ws.volume:
            raise ValueError(f"Partition.from_dict: tile volumes sum to {total}, workspace volume is {ws.volume}")
        p._cache_version = -1
        return p
