"""The traffic signal ahead of the car on its lane, from a map's lanes and the signals' states.

Pure geometry in the global frame (x, y in metres, headings in radians from +x), no I/O. Waymo
Motion dataset maps give each lane as a polyline of its centre in its direction of travel, with
the lanes it continues into (its exit lanes); a signal's lane state names the lane it controls
and the stop point where a car of that lane stops (docs/waymo-format.md).

- The car's lane is the lane whose centre passes nearest its position, within
  ``LANE_HALF_WIDTH_M``, among lanes heading within ``HEADING_TOLERANCE_RAD`` of the car's
  heading: an oncoming lane or a crossing one is never its lane. Its position along that lane
  is the arc length of the nearest point.
- From there the lane graph is searched forward, along exit lanes, up to ``RANGE_M``: the first
  controlled stop point ahead is the one nearest along the lanes, over every branch (which way
  the car turns is not known at that frame; taking it from its later path would put the future
  into an input). A stop point is placed on its own lane by projection.
- A stop point behind the car (its arc length on the car's own lane below the car's) has been
  passed and is ignored; one on a lane not reachable ahead (the next lane over, the oncoming
  side) never counts.

Distances are from the car's position (the origin of its vehicle frame, a Motion dataset
track's box centre), not its front bumper.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np

from feature_store.geometry import wrap_angle
from feature_store.schema import SIGNAL_STATES

LANE_HALF_WIDTH_M = 2.5  # a car this far from a lane's centre is still on it (lanes ~3.7 m)
HEADING_TOLERANCE_RAD = math.pi / 4
RANGE_M = 150.0  # how far along the lanes a stop point counts as ahead
# A signal's state as the car must treat it: 0 go, 1 caution, 2 stop; an arrow or a flashing
# light as its plain kind. UNKNOWN has no level (the feature is then null, never guessed).
STOP_LEVEL = {
    "ARROW_STOP": 2,
    "ARROW_CAUTION": 1,
    "ARROW_GO": 0,
    "STOP": 2,
    "CAUTION": 1,
    "GO": 0,
    "FLASHING_STOP": 2,
    "FLASHING_CAUTION": 1,
}
_LEVEL_OF_CODE = np.array([STOP_LEVEL.get(n, np.nan) for n in SIGNAL_STATES])
# Frames x segments compared at once when locating the car (bounds the memory on big maps).
_CHUNK_CELLS = 2_000_000


@dataclass(frozen=True)
class LaneGraph:
    """A map's lanes: ``ids`` ``(K,)`` int64, ``polylines`` K arrays ``(P_k, 2)`` of centre
    points (x, y; global frame, m) in the direction of travel, ``exits`` the ids each lane
    continues into (ids not among ``ids`` are ignored: a map cut at its edge)."""

    ids: np.ndarray
    polylines: tuple[np.ndarray, ...]
    exits: tuple[tuple[int, ...], ...]
    # Derived: every lane's segments, concatenated (start, vector, length, lane, arc length at
    # its start), and each lane's length and exit lanes as indices.
    _seg: tuple = field(init=False, repr=False, compare=False)
    length_m: np.ndarray = field(init=False, repr=False, compare=False)
    exit_index: tuple[tuple[int, ...], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=np.int64)
        if not (len(ids) == len(self.polylines) == len(self.exits)):
            raise ValueError("ids, polylines and exits must have one entry per lane")
        starts, vecs, lanes, s0, lengths = [], [], [], [], []
        for k, line in enumerate(self.polylines):
            p = np.asarray(line, dtype=float).reshape(-1, 2)
            v = np.diff(p, axis=0)
            seg_len = np.hypot(v[:, 0], v[:, 1])
            keep = seg_len > 0  # repeated points make no segment
            cum = np.concatenate(([0.0], np.cumsum(seg_len)))
            starts.append(p[:-1][keep])
            vecs.append(v[keep])
            lanes.append(np.full(int(keep.sum()), k, dtype=np.int64))
            s0.append(cum[:-1][keep])
            lengths.append(cum[-1])
        cat = np.concatenate if starts else None
        seg = (
            (cat(starts), cat(vecs), cat(lanes), cat(s0))
            if cat
            else (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0))
        )
        index = {int(i): k for k, i in enumerate(ids)}
        exit_index = tuple(tuple(index[e] for e in ex if e in index) for ex in self.exits)
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "_seg", seg)
        object.__setattr__(self, "length_m", np.array(lengths, dtype=float))
        object.__setattr__(self, "exit_index", exit_index)

    def index_of(self, lane_id: int) -> int:
        """The position of lane ``lane_id`` in ``ids`` (-1: not in the map)."""
        hits = np.flatnonzero(self.ids == lane_id)
        return int(hits[0]) if len(hits) else -1


def _nearest(
    graph: LaneGraph, xy: np.ndarray, heading: np.ndarray | None, lanes: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For points ``xy`` ``(N, 2)``: the nearest lane segment's lane, the arc length of the
    nearest point on it and the distance to it (lane -1, distance inf: none). ``heading``
    ``(N,)``: only segments heading within ``HEADING_TOLERANCE_RAD`` count. ``lanes`` ``(N,)``:
    only that lane's segments count for each point."""
    start, vec, seg_lane, s0 = graph._seg
    n = len(xy)
    out_lane = np.full(n, -1, dtype=np.int64)
    out_s = np.zeros(n)
    out_d = np.full(n, np.inf)
    if not len(start) or not n:
        return out_lane, out_s, out_d
    len2 = np.einsum("ij,ij->i", vec, vec)
    seg_heading = np.arctan2(vec[:, 1], vec[:, 0])
    step = max(1, _CHUNK_CELLS // len(start))
    for lo in range(0, n, step):
        p = xy[lo : lo + step, None, :]  # (n, 1, 2)
        u = np.clip(np.einsum("nsj,sj->ns", p - start, vec) / len2, 0.0, 1.0)
        gap = p - (start + u[..., None] * vec)
        d = np.hypot(gap[..., 0], gap[..., 1])
        if heading is not None:
            turn = np.abs(wrap_angle(seg_heading[None, :] - heading[lo : lo + step, None]))
            d = np.where(turn <= HEADING_TOLERANCE_RAD, d, np.inf)
        if lanes is not None:
            d = np.where(seg_lane[None, :] == lanes[lo : lo + step, None], d, np.inf)
        j = np.argmin(d, axis=1)
        rows = np.arange(len(j))
        out_d[lo : lo + step] = d[rows, j]
        out_lane[lo : lo + step] = np.where(np.isfinite(d[rows, j]), seg_lane[j], -1)
        out_s[lo : lo + step] = s0[j] + u[rows, j] * np.sqrt(len2[j])
    return out_lane, out_s, out_d


def locate(
    graph: LaneGraph, xy: np.ndarray, heading_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The car's lane ``(T,)`` (an index into ``graph.ids``; -1: on no lane) and its arc length
    along it ``(T,)`` (m), for positions ``xy`` ``(T, 2)`` and headings ``(T,)``."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    lane, s, d = _nearest(graph, xy, np.asarray(heading_rad, dtype=float).reshape(-1))
    on = d <= LANE_HALF_WIDTH_M
    return np.where(on, lane, -1), np.where(on, s, 0.0)


def stop_arc_length(graph: LaneGraph, lane: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Arc length ``(M,)`` (m) of each stop point ``xy`` ``(M, 2)`` projected on its lane
    ``lane`` ``(M,)`` (indices into ``graph.ids``; NaN where the lane is -1)."""
    lane = np.asarray(lane, dtype=np.int64)
    _, s, d = _nearest(graph, np.asarray(xy, dtype=float).reshape(-1, 2), None, lane)
    return np.where((lane >= 0) & np.isfinite(d), s, np.nan)


def distance_ahead(
    graph: LaneGraph,
    lane: int,
    s_m: float,
    stops: dict[int, list[tuple[float, int]]],
    range_m: float = RANGE_M,
) -> tuple[float, int]:
    """Distance (m) along the lanes from arc length ``s_m`` on ``lane`` to the nearest stop
    point ahead within ``range_m``, and that stop's id; ``(nan, -1)`` when there is none.

    ``stops``: lane index -> ``(arc length on that lane, stop id)`` of its controlled stop
    points. The search follows exit lanes in order of distance (Dijkstra); on the car's own
    lane only stops at or past ``s_m`` count."""
    best, best_id = math.inf, -1
    queue = [(-s_m, lane)]  # (distance from the car to the lane's start, lane)
    seen: dict[int, float] = {}
    while queue:
        offset, k = heapq.heappop(queue)
        if offset >= best or offset > range_m or seen.get(k, math.inf) <= offset:
            continue
        seen[k] = offset
        for s_stop, stop_id in stops.get(k, ()):
            dist = offset + s_stop
            if 0.0 <= dist < best:
                best, best_id = dist, stop_id
        for e in graph.exit_index[k]:
            heapq.heappush(queue, (offset + graph.length_m[k], e))
    return (best, best_id) if best <= range_m else (math.nan, -1)


@dataclass(frozen=True)
class SignalInputs:
    """A scenario's lanes and its signals' lane states, flattened over time (M rows).

    ``timestamp_micros`` ``(M,)``: the step each state is of; ``lane_id`` ``(M,)`` int64, the
    controlled lane's map id; ``state`` ``(M,)`` int, the code of ``schema.SIGNAL_STATES``;
    ``stop_point`` ``(M, 3)`` m, global frame."""

    lanes: LaneGraph
    timestamp_micros: np.ndarray
    lane_id: np.ndarray
    state: np.ndarray
    stop_point: np.ndarray


def signal_ahead(
    signals: SignalInputs,
    timestamp_micros: np.ndarray,
    xy: np.ndarray,
    heading_rad: np.ndarray,
    range_m: float = RANGE_M,
) -> tuple[np.ndarray, np.ndarray]:
    """Per frame ``(T,)``: the state code (``schema.SIGNAL_STATES``) of the first controlled
    stop point on the car's lane ahead and its distance along the lanes (m); -1 and NaN where
    there is none within ``range_m`` (or the car is on no lane). Frames are matched to the
    signal states of their own timestamp."""
    t = len(timestamp_micros)
    state_out = np.full(t, -1, dtype=np.int64)
    dist_out = np.full(t, np.nan)
    graph = signals.lanes
    if not len(signals.lane_id) or not len(graph.ids):
        return state_out, dist_out
    stop_lane = np.array([graph.index_of(int(i)) for i in signals.lane_id], dtype=np.int64)
    stop_s = stop_arc_length(graph, stop_lane, np.asarray(signals.stop_point)[:, :2])
    by_time: dict[int, dict[int, list[tuple[float, int]]]] = {}
    for m in np.flatnonzero((stop_lane >= 0) & np.isfinite(stop_s)):
        at = by_time.setdefault(int(signals.timestamp_micros[m]), {})
        at.setdefault(int(stop_lane[m]), []).append((float(stop_s[m]), int(m)))
    lane, s = locate(graph, xy, heading_rad)
    for f in range(t):
        stops = by_time.get(int(timestamp_micros[f]))
        if stops is None or lane[f] < 0:
            continue
        dist, m = distance_ahead(graph, int(lane[f]), float(s[f]), stops, range_m)
        if m >= 0:
            state_out[f], dist_out[f] = int(signals.state[m]), dist
    return state_out, dist_out


def stop_level(state_code: np.ndarray) -> np.ndarray:
    """``(T,)`` float: ``STOP_LEVEL`` of each state code, NaN for UNKNOWN or a code with no
    name; -1 (no signal ahead) is 0, go: nothing to stop for."""
    code = np.asarray(state_code, dtype=np.int64)
    known = (code >= 0) & (code < len(_LEVEL_OF_CODE))
    out = np.where(known, _LEVEL_OF_CODE[np.clip(code, 0, len(_LEVEL_OF_CODE) - 1)], np.nan)
    return np.where(code == -1, 0.0, out)
