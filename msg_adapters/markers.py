"""Abstraction and policy -> visualization_msgs/MarkerArray (RViz / Foxglove).

The same layers as the run figure (``blind-planner plot``). Namespaces: ``tiles`` (one flat cube per
tile: observed grey, blind dark, identified green, start yellow, target gold), ``facets`` (a short
arrow per certified facet, blue, per explorable facet, orange (worth a try, docs/ARCHITECTURE.md
§4.11), and per excluded facet, red, from the tile's ``facet_labels``; id
``tile * 2n + facet``), ``policy`` (an arrow per tile toward its policy facet: blue observed, red
blind), ``route`` (a red line strip through the nominal route's tile centres, id 0). Every id is
stable, so a viewer updates in place; a DELETEALL first clears tiles that a split retired. :func:`vehicle_marker` is the
vehicle (the run monitor's ``blind_planner/vehicle_marker``): a sphere at the true position, green
when the gate can see it, red inside a blind region.
"""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from .stamps import ns_to_stamp

_COLORS = {
    "observed": (0.7, 0.7, 0.7, 0.25), "identified": (0.2, 0.8, 0.2, 0.35), "blind": (0.1, 0.1, 0.1, 0.6),
    "target": (1.0, 0.8, 0.0, 0.6), "arrow_obs": (0.1, 0.3, 1.0, 0.9), "arrow_blind": (1.0, 0.1, 0.1, 0.9),
    "route": (1.0, 0.0, 0.0, 1.0), "start": (1.0, 1.0, 0.0, 0.6), "certified": (0.1, 0.3, 1.0, 0.8),
    "excluded": (1.0, 0.1, 0.1, 0.8), "explorable": (1.0, 0.55, 0.1, 0.8),
    "vehicle_seen": (0.1, 0.8, 0.1, 1.0), "vehicle_blind": (0.9, 0.1, 0.1, 1.0),
}
#: Diameter of the vehicle sphere (m).
VEHICLE_SIZE_M = 0.3


def _color(name: str) -> ColorRGBA:
    r, g, b, a = _COLORS[name]
    return ColorRGBA(r=r, g=g, b=b, a=a)


def _point(x, z: float = 0.0) -> Point:
    x = list(np.asarray(x, dtype=float)) + [0.0, 0.0]
    return Point(x=float(x[0]), y=float(x[1]), z=float(z if len(x) <= 4 else x[2]))


def abstraction_markers(abstraction, policy=None, stamp_ns: int = 0, frame_id: str = "map") -> MarkerArray:
    """Markers for the tiles, the policy's arrows and the nominal route (planar view)."""
    arr = MarkerArray()
    clear = Marker()
    clear.action = Marker.DELETEALL
    arr.markers.append(clear)
    stamp = ns_to_stamp(stamp_ns)
    for tid, info in sorted(abstraction.tiles.items()):
        m = Marker()
        m.header.frame_id, m.header.stamp = frame_id, stamp
        m.ns, m.id, m.type, m.action = "tiles", int(tid), Marker.CUBE, Marker.ADD
        c = info.box.center
        m.pose.position = _point(c)
        m.pose.orientation.w = 1.0
        size = list(info.box.size) + [0.02, 0.02]
        m.scale.x, m.scale.y, m.scale.z = float(size[0]) * 0.98, float(size[1]) * 0.98, 0.02
        start = policy is not None and tid == getattr(policy, "start_tile", None)
        kind = "target" if tid == abstraction.target_tile else "start" if start else (
            "blind" if info.blind else ("identified" if info.identified else "observed"))
        m.color = _color(kind)
        arr.markers.append(m)
        labels = list(getattr(info, "facet_labels", []) or [])
        for facet, label in enumerate(labels):
            if label not in ("certified", "explorable", "excluded"):
                continue
            f = Marker()
            f.header.frame_id, f.header.stamp = frame_id, stamp
            f.ns, f.id, f.type, f.action = "facets", int(tid) * len(labels) + facet, Marker.ARROW, Marker.ADD
            mid = np.asarray(info.box.facet_center(facet), dtype=float)
            f.points = [_point(c + 0.6 * (mid - c), 0.03), _point(c + 0.9 * (mid - c), 0.03)]
            f.scale.x, f.scale.y, f.scale.z = 0.03, 0.08, 0.06
            f.color = _color(label)
            arr.markers.append(f)
        if policy is not None and tid in policy.actions:
            facet, _ = policy.actions[tid]
            a = Marker()
            a.header.frame_id, a.header.stamp = frame_id, stamp
            a.ns, a.id, a.type, a.action = "policy", int(tid), Marker.ARROW, Marker.ADD
            a.points = [_point(c, 0.05), _point(0.5 * (c + info.box.facet_center(facet)), 0.05)]
            a.scale.x, a.scale.y, a.scale.z = 0.05, 0.12, 0.1
            a.color = _color("arrow_blind" if info.blind else "arrow_obs")
            arr.markers.append(a)
    route = [t for t in (getattr(policy, "route", None) or []) if t in abstraction.tiles]
    if len(route) >= 2:
        r = Marker()
        r.header.frame_id, r.header.stamp = frame_id, stamp
        r.ns, r.id, r.type, r.action = "route", 0, Marker.LINE_STRIP, Marker.ADD
        r.pose.orientation.w = 1.0
        r.points = [_point(abstraction.tiles[t].box.center, 0.08) for t in route]
        r.scale.x = 0.06
        r.color = _color("route")
        arr.markers.append(r)
    return arr


def vehicle_marker(x, stamp_ns: int, blind: bool, altitude: float = 0.0, frame_id: str = "map") -> Marker:
    """The vehicle at true position ``x`` (ns ``vehicle``, id 0: a viewer moves it in place)."""
    m = Marker()
    m.header.frame_id, m.header.stamp = frame_id, ns_to_stamp(stamp_ns)
    m.ns, m.id, m.type, m.action = "vehicle", 0, Marker.SPHERE, Marker.ADD
    m.pose.position = _point(x, altitude)
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = VEHICLE_SIZE_M
    m.color = _color("vehicle_blind" if blind else "vehicle_seen")
    return m
