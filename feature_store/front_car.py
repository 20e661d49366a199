"""Front-car detection: which vehicle box, if any, the car is following in each frame.

Two detectors, both testing the true ground footprint of each VEHICLE label (its oriented
rectangle: centre, length, width and heading, vehicle frame of its frame), nearest hit wins:

- ``paper`` (the seed paper's "rectangular ray"): the region {x > 0, |y| <= tolerance} of the
  vehicle frame, a ray from the car's origin along its heading (+x) widened by the lateral
  detection tolerance (tolerance 0: the half-line y = 0, x > 0). The test is exact: the
  footprint is clipped to the slab |y| <= tolerance and the clipped part must reach x > 0.
  Distance = where the ray enters the footprint: the least x of the clipped part, floored at 0.
- ``corrected``: a corridor that follows the car's path, the circular arc of the car's current
  curvature (kinematics.path_curvature), half-width ``tolerance`` around the arc, from s = 0 to
  ``max_range_m`` along the arc. The footprint's boundary is sampled (corners plus
  ``samples_per_edge - 1`` points per edge), mapped to the arc's (s, d) coordinates
  (geometry.path_coordinates) and the mapped polygon clipped to |d| <= tolerance exactly as
  above. Approximation: a straight edge maps to a slightly curved one in (s, d); between two
  samples it is taken straight, an error of about (edge / samples_per_edge)^2 * |kappa| / 8
  (5 mm for a 5 m edge, 4 samples, radius 80 m). With kappa = 0 and no bend it is exact and equals
  the paper's. The corridor also ends after a quarter turn (|kappa| s <= pi / 2): beyond it the
  circle doubles back and "along the path" stops meaning "ahead"; a footprint with any sample
  beyond it is not a hit. At the entry to or exit from a curve the car's own curvature is not
  the road's ahead: the corridor then bends along a clothoid to meet each box tangentially, no
  more than the frame's vehicles agree the road bends (``road_bend_rate``), see
  ``corridor_hits`` (``bend_to_heading_rad``; 0 gives the plain arc).

Distances are metres along the ray / arc from the vehicle origin (vehicle frame of that frame).
Pure functions over all labels of a segment at once (no loop over frames).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from feature_store.geometry import (
    box_footprint_corners,
    path_coordinates,
    sample_polygon_boundary,
    wrap_angle,
)

TYPE_VEHICLE = 1  # Label.Type
DEFAULT_TOLERANCE_M = 1.0
DEFAULT_CORRIDOR_RANGE_M = 100.0
DEFAULT_SAMPLES_PER_EDGE = 4
DEFAULT_BEND_TO_HEADING_RAD = 0.5
# Boxes nearer than this (m along the arc) do not vote on the road's bend: a heading error of
# 0.01 rad at s means a bend-rate error of 0.02 / s^2, large near the car, and the bend hardly
# moves a near box anyway.
MIN_BEND_EVIDENCE_M = 10.0


@dataclass(frozen=True)
class FrontCar:
    """The front car of each of a segment's T frames.

    ``found`` ``(T,)`` bool; ``label_index`` ``(T,)`` int64, the index of the chosen label in the
    segment's flattened label arrays (-1 where none); ``distance_m`` ``(T,)`` float, metres along
    the detector's ray or arc from the car's origin to where it enters the footprint (0 where
    none).
    """

    found: np.ndarray
    label_index: np.ndarray
    distance_m: np.ndarray


def slab_extent(
    polygons_uv: np.ndarray, half_width_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The u-range of each polygon's part inside the slab |v| <= half_width_m.

    ``polygons_uv`` ``(N, M, 2)``: closed polygons (vertex M - 1 joins vertex 0) in some (u, v)
    coordinates. Returns ``(nonempty (N,) bool, u_min (N,), u_max (N,))``, u_min = +inf and
    u_max = -inf where the polygon misses the slab. Exact for polygons: the clipped part's
    extreme u lies at a vertex inside the slab or where an edge crosses v = ±half_width_m, and a
    bounded polygon meets the (unbounded) slab only through such points.
    """
    p = np.asarray(polygons_uv, dtype=float)
    u0, v0 = p[..., 0], p[..., 1]
    u1, v1 = np.roll(u0, -1, axis=-1), np.roll(v0, -1, axis=-1)
    h = float(half_width_m)
    inside = np.abs(v0) <= h
    cand_min = [np.where(inside, u0, np.inf)]
    cand_max = [np.where(inside, u0, -np.inf)]
    dv = v1 - v0
    moving = dv != 0.0  # an edge along a boundary line has its ends among the vertices
    for c in (-h, h):
        crosses = moving & ((v0 - c) * (v1 - c) <= 0.0)
        frac = (c - v0) / np.where(moving, dv, 1.0)
        u = u0 + frac * (u1 - u0)
        cand_min.append(np.where(crosses, u, np.inf))
        cand_max.append(np.where(crosses, u, -np.inf))
    u_min = np.min(np.concatenate(cand_min, axis=-1), axis=-1)
    u_max = np.max(np.concatenate(cand_max, axis=-1), axis=-1)
    return np.isfinite(u_min), u_min, u_max


def _footprints(
    box_center: np.ndarray, box_size: np.ndarray, box_heading: np.ndarray
) -> np.ndarray:
    """Footprint corners ``(N, 4, 2)`` (vehicle frame, m) of boxes with centre ``(N, 3)``,
    size ``(N, 3)`` (length, width, height) and heading ``(N,)``."""
    center = np.asarray(box_center, dtype=float).reshape(-1, 3)
    size = np.asarray(box_size, dtype=float).reshape(-1, 3)
    return box_footprint_corners(center[:, :2], size[:, 0], size[:, 1], box_heading)


def _entry(
    nonempty: np.ndarray, u_min: np.ndarray, u_max: np.ndarray, max_range_m: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """Hit (clipped part reaches u > 0, starts within range) and entry distance max(u_min, 0)."""
    hit = nonempty & (u_max > 0.0)
    if max_range_m is not None:
        hit &= u_min <= max_range_m
    return hit, np.where(hit, np.maximum(u_min, 0.0), 0.0)


def ray_hits(
    box_center: np.ndarray,
    box_size: np.ndarray,
    box_heading: np.ndarray,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    max_range_m: float | None = None,
    ignore_heading: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's rectangular ray {x > 0, |y| <= tolerance_m} against box footprints.

    Boxes: ``box_center`` ``(N, 3)`` vehicle frame m, ``box_size`` ``(N, 3)`` (length, width,
    height) m, ``box_heading`` ``(N,)`` rad from the vehicle's +x. ``ignore_heading`` treats every
    box as axis-aligned, the authors' code's defect, kept available only to reproduce it.
    Returns ``(hit (N,) bool, entry_m (N,))``: where the ray enters the footprint, metres along
    +x (0 for a box around the origin, and where not hit). ``max_range_m``: None, no limit
    (the paper has none).
    """
    heading = np.asarray(box_heading, dtype=float)
    if ignore_heading:
        heading = np.zeros_like(heading)
    corners = _footprints(box_center, box_size, heading)
    return _entry(*slab_extent(corners, tolerance_m), max_range_m)


def _centre_on_path(
    box_center: np.ndarray, box_heading: np.ndarray, curvature_per_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(s_c, d_c, dh)`` ``(N,)`` each: the box centres' arc length and offset (m) on the arc
    of ``curvature_per_m`` and their heading minus the arc's tangent there (rad, wrapped)."""
    center = np.asarray(box_center, dtype=float).reshape(-1, 3)[:, :2]
    kappa = np.asarray(curvature_per_m, dtype=float).reshape(-1)
    s_c, d_c, phi_c = path_coordinates(center, kappa)
    return s_c, d_c, wrap_angle(np.asarray(box_heading, dtype=float).reshape(-1) - phi_c)


def heading_offsets(
    box_center: np.ndarray, box_heading: np.ndarray, curvature_per_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each box centre's arc length ``s_c`` (m) on the arc of ``curvature_per_m`` ``(N,)`` and
    its heading minus the arc's tangent there, ``dh`` (rad, wrapped), ``(N,)`` each."""
    s_c, _, dh = _centre_on_path(box_center, box_heading, curvature_per_m)
    return s_c, dh


def road_bend_rate(
    n_frames: int,
    label_frame: np.ndarray,
    s_c: np.ndarray,
    dh: np.ndarray,
    votes: np.ndarray,
) -> np.ndarray:
    """Per frame ``(T,)``, the clothoid rate c (1/m^2) of the road ahead that its boxes agree on.

    A box following the road at arc length ``s_c`` turned ``dh`` from the arc implies
    c = 2 dh / s_c^2 (``corridor_hits``); the frame's value is the median over the boxes with
    ``votes`` ``(N,)`` True, 0 in a frame without any. Why a median: a car changing lanes is
    turned by its lane change, not by the road (0.1-0.2 rad for a few seconds), and with others
    in view it is outvoted.
    """
    frame = _check_frames(n_frames, label_frame)
    s = np.asarray(s_c, dtype=float)
    c = 2.0 * np.asarray(dh, dtype=float) / np.where(s > 0.0, s, 1.0) ** 2
    voting = np.asarray(votes, dtype=bool) & (s > 0.0)
    f, c = frame[voting], c[voting]
    order = np.lexsort((c, f))
    f, c = f[order], c[order]
    count = np.bincount(f, minlength=n_frames)
    start = np.concatenate(([0], np.cumsum(count)[:-1]))
    has = count > 0
    lo = start[has] + (count[has] - 1) // 2
    hi = start[has] + count[has] // 2
    out = np.zeros(n_frames, dtype=float)
    out[has] = 0.5 * (c[lo] + c[hi])
    return out


def corridor_hits(
    box_center: np.ndarray,
    box_size: np.ndarray,
    box_heading: np.ndarray,
    curvature_per_m: np.ndarray,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    max_range_m: float = DEFAULT_CORRIDOR_RANGE_M,
    samples_per_edge: int = DEFAULT_SAMPLES_PER_EDGE,
    bend_to_heading_rad: float = DEFAULT_BEND_TO_HEADING_RAD,
    bend_rate_per_m2: np.ndarray | None = None,
    prefilter: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """The path corridor {0 < s <= max_range_m, |d| <= tolerance_m} against box footprints.

    Boxes as in ``ray_hits``; ``curvature_per_m`` ``(N,)`` is the car's path curvature (1/m,
    left positive) in each box's frame. Returns ``(hit (N,) bool, entry_m (N,))``, entry being
    the arc length (m) at which the corridor enters the footprint (0 where not hit).

    ``bend_to_heading_rad``: 0 gives the plain arc. Above 0, a box whose heading differs from
    the arc's tangent at its centre by dh with |dh| <= bend_to_heading_rad is tested against a
    corridor bent along a clothoid: a curvature changing linearly along the path (as road curves
    are built) deviates from the arc by e(s) = c s^3 / 6 with slope e'(s) = c s^2 / 2; the box
    is tested at offset d - e(s_c), s_c its centre's arc length. Each box's own heading asks for
    c = 2 dh / s_c^2, the corridor meeting it tangentially (e = s_c dh / 3). ``bend_rate_per_m2``
    ``(N,)``, the c its frame's vehicles agree on (``road_bend_rate``), bounds that: e is the
    smaller of the two bends where they turn the same way, 0 where they do not. So a car turned
    by its own lane change is not bent to when the others do not turn (a car cutting in stays
    in the corridor, one cutting out leaves it), and a far box is never bent by more than its
    own heading asks (a clothoid rate from near boxes, extrapolated as s^3, could be metres
    off). None: the box's own bend alone. Why bend at all: at the
    entry to or exit from a curve the car's own curvature is not the road's ahead, and a car in
    the own lane 40-70 m ahead drifts metres off the plain arc, while a car in the next lane
    keeps its lane offset whatever the bend. Boxes turned further (crossing or oncoming
    traffic) get the plain arc.

    ``prefilter``: sample only the boxes that can reach the corridor. The offset d is a signed
    distance to the path (1-Lipschitz), so a box whose centre lies further than tolerance plus
    its half-diagonal from the (bent) corridor cannot touch it; the result is the same, and
    cheaper where most labels are parked, oncoming or in other lanes.
    """
    center = np.asarray(box_center, dtype=float).reshape(-1, 3)
    size = np.asarray(box_size, dtype=float).reshape(-1, 3)
    heading = np.asarray(box_heading, dtype=float).reshape(-1)
    kappa = np.asarray(curvature_per_m, dtype=float).reshape(-1)
    s_c, d_c, dh = _centre_on_path(center, heading, kappa)
    shift = np.zeros_like(kappa)  # the bend e, the same for every point of a box
    if bend_to_heading_rad > 0.0:
        bend = (np.abs(dh) <= bend_to_heading_rad) & (s_c > 0.0)
        e = s_c * dh / 3.0
        if bend_rate_per_m2 is not None:
            road = np.asarray(bend_rate_per_m2, dtype=float).reshape(-1) * s_c**3 / 6.0
            agree = np.sign(road) == np.sign(e)
            e = np.where(agree, np.sign(e) * np.minimum(np.abs(e), np.abs(road)), 0.0)
        shift = np.where(bend, e, 0.0)
    hit = np.zeros(kappa.shape, dtype=bool)
    entry = np.zeros(kappa.shape, dtype=float)
    reach = 0.5 * np.hypot(size[:, 0], size[:, 1])
    cand = np.abs(d_c - shift) <= tolerance_m + reach + 1e-9 if prefilter else np.ones_like(hit)
    if not cand.any():
        return hit, entry
    corners = _footprints(center[cand], size[cand], heading[cand])
    boundary = sample_polygon_boundary(corners, samples_per_edge)  # (n, 4K, 2)
    s, d, phi = path_coordinates(boundary, kappa[cand, None])
    d = d - shift[cand, None]
    within_turn = np.all(np.abs(phi) <= 0.5 * np.pi, axis=-1)
    h, u = _entry(*slab_extent(np.stack([s, d], axis=-1), tolerance_m), max_range_m)
    h &= within_turn
    hit[cand] = h
    entry[cand] = np.where(h, u, 0.0)
    return hit, entry


def _check_frames(n_frames: int, label_frame: np.ndarray) -> np.ndarray:
    """``label_frame`` as int64, after checking every index lies in 0 .. n_frames - 1."""
    frame = np.asarray(label_frame, dtype=np.int64)
    if frame.size and (frame.min() < 0 or frame.max() >= n_frames):
        raise ValueError(f"label_frame outside 0..{n_frames - 1}")
    return frame


def nearest_per_frame(
    n_frames: int, label_frame: np.ndarray, hit: np.ndarray, distance_m: np.ndarray
) -> FrontCar:
    """Per frame, the hit label with the least distance (ties: the lower label index).

    ``label_frame`` ``(N,)`` frame index of each label; ``hit`` ``(N,)`` bool; ``distance_m``
    ``(N,)``. Frames without a hit get found False, label_index -1, distance 0.
    """
    frame = _check_frames(n_frames, label_frame)
    dist = np.where(hit, np.asarray(distance_m, dtype=float), np.inf)
    order = np.lexsort((np.arange(frame.size), dist, frame))  # by frame, then distance, index
    f_sorted = frame[order]
    first = np.ones(order.size, dtype=bool)
    first[1:] = f_sorted[1:] != f_sorted[:-1]
    best = order[first]
    best = best[np.isfinite(dist[best])]
    found = np.zeros(n_frames, dtype=bool)
    index = np.full(n_frames, -1, dtype=np.int64)
    out_dist = np.zeros(n_frames, dtype=float)
    found[frame[best]] = True
    index[frame[best]] = best
    out_dist[frame[best]] = dist[best]
    return FrontCar(found=found, label_index=index, distance_m=out_dist)


def detect_front_paper(
    n_frames: int,
    label_frame: np.ndarray,
    label_type: np.ndarray,
    box_center: np.ndarray,
    box_size: np.ndarray,
    box_heading: np.ndarray,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    max_range_m: float | None = None,
    ignore_heading: bool = False,
) -> FrontCar:
    """The paper's detector over a segment's flattened labels ``(N,)`` (see ``ray_hits``).

    Only labels of type TYPE_VEHICLE take part.
    """
    hit, entry = ray_hits(
        box_center, box_size, box_heading, tolerance_m, max_range_m, ignore_heading
    )
    hit &= np.asarray(label_type) == TYPE_VEHICLE
    return nearest_per_frame(n_frames, label_frame, hit, entry)


def detect_front_corrected(
    n_frames: int,
    label_frame: np.ndarray,
    label_type: np.ndarray,
    box_center: np.ndarray,
    box_size: np.ndarray,
    box_heading: np.ndarray,
    curvature_per_m: np.ndarray,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    max_range_m: float = DEFAULT_CORRIDOR_RANGE_M,
    samples_per_edge: int = DEFAULT_SAMPLES_PER_EDGE,
    bend_to_heading_rad: float = DEFAULT_BEND_TO_HEADING_RAD,
) -> FrontCar:
    """The path-following detector over a segment's labels (see ``corridor_hits``).

    ``curvature_per_m`` ``(T,)`` is the car's path curvature per frame (1/m, left positive,
    kinematics.path_curvature). Only labels of type TYPE_VEHICLE take part. The corridor bends
    at the frame's ``road_bend_rate``, voted by its vehicles at least ``MIN_BEND_EVIDENCE_M``
    ahead along the arc and turned at most ``bend_to_heading_rad`` from it.
    """
    frame = _check_frames(n_frames, label_frame)
    kappa = np.asarray(curvature_per_m, dtype=float)
    if kappa.shape != (n_frames,):
        raise ValueError(f"curvature_per_m must have shape ({n_frames},), got {kappa.shape}")
    vehicle = np.asarray(label_type) == TYPE_VEHICLE
    s_c, dh = heading_offsets(box_center, box_heading, kappa[frame])
    votes = vehicle & (np.abs(dh) <= bend_to_heading_rad) & (s_c >= MIN_BEND_EVIDENCE_M)
    rate = road_bend_rate(n_frames, frame, s_c, dh, votes)
    v = np.flatnonzero(vehicle)  # only vehicles are tested (the geometry is the costly part)
    hit = np.zeros(frame.size, dtype=bool)
    entry = np.zeros(frame.size, dtype=float)
    hit[v], entry[v] = corridor_hits(
        np.asarray(box_center, dtype=float).reshape(-1, 3)[v],
        np.asarray(box_size, dtype=float).reshape(-1, 3)[v],
        np.asarray(box_heading, dtype=float).reshape(-1)[v],
        kappa[frame][v],
        tolerance_m,
        max_range_m,
        samples_per_edge,
        bend_to_heading_rad,
        rate[frame][v],
    )
    return nearest_per_frame(n_frames, frame, hit, entry)
