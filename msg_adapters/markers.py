"""Abstraction and policy -> visualization_msgs/MarkerArray (RViz / Foxglove).

Namespaces: ``tiles`` (one flat cube per tile: observed grey, blind dark, identified green,
target gold), ``policy`` (an arrow per tile toward its policy facet: blue observed, red blind),
``route`` (a line strip through the nominal route's facet midpoints). :func:`vehicle_marker` is the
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
    "route": (1.0, 0.0, 0.0, 1.0), "vehicle_seen": (0.1, 0.8, 0.1, 1.0), "vehicle_blind": (0.9, 0.1, 0.1, 1.0),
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
        kind = "target" if tid == abstraction.target_tile else (
            "blind" if info.blind else ("identified" if info.identified else "observed"))
        m.color = _color(kind)
        arr.markers.append(m)
        if policy is not None and tid in policy.actions:
            facet, _ = policy.actions[tid]
            a = Marker()
            a.header.frame_id, a.header.stamp = frame_id, stamp
            a.ns, a.id, a.type, a.action = "policy", int(tid), Marker.ARROW, Marker.ADD
            a.points = [_point(c, 0.05), _point(0.5 * (c + info.box.facet_center(facet)), 0.05)]
            a.scale.x, a.scale.y, a.scale.z = 0.05, 0.12, 0.1
            a.color = _color("arrow_blind" if info.blind else "arrow_obs")
            arr.markers.append(a)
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
