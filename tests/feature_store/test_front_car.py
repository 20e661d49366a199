"""Front-car detection on hand-placed boxes: straight, adjacent lane, heading, nearest, curves."""

import numpy as np

from feature_store import front_car as fc

CAR = (4.5, 1.8, 1.5)  # length, width, height (m)


def boxes(*specs):
    """(frame, type, x, y, heading) tuples → the flattened label arrays of the detectors."""
    arr = np.array(specs, dtype=float).reshape(-1, 5)
    frame = arr[:, 0].astype(np.int64)
    kind = arr[:, 1].astype(np.int64)
    center = np.column_stack([arr[:, 2], arr[:, 3], np.zeros(len(arr))])
    size = np.tile(CAR, (len(arr), 1))
    return frame, kind, center, size, arr[:, 4]


def paper(n_frames, labels, **kw):
    return fc.detect_front_paper(n_frames, *labels, **kw)


def corrected(n_frames, labels, kappa, **kw):
    return fc.detect_front_corrected(n_frames, *labels, np.asarray(kappa, dtype=float), **kw)


def on_arc(radius, s, offset=0.0):
    """(x, y, heading) of a point s along a left arc of ``radius``, ``offset`` to its left."""
    phi = s / radius
    r = radius - offset
    return r * np.sin(phi), radius - r * np.cos(phi), phi


def test_car_straight_ahead():
    labels = boxes((0, 1, 20.0, 0.0, 0.0))
    for front in (paper(1, labels), corrected(1, labels, [0.0])):
        np.testing.assert_array_equal(front.found, [True])
        np.testing.assert_array_equal(front.label_index, [0])
        np.testing.assert_allclose(front.distance_m, [20.0 - 2.25])  # its rear bumper


def test_adjacent_lane_not_detected_at_1m():
    labels = boxes((0, 1, 20.0, 3.5, 0.0), (1, 1, 20.0, -3.5, 0.0))
    for front in (paper(2, labels), corrected(2, labels, [0.0, 0.0])):
        np.testing.assert_array_equal(front.found, [False, False])
    # Its near side is 3.5 - 0.9 = 2.6 m off the axis: a 3 m tolerance reaches it.
    np.testing.assert_array_equal(paper(2, labels, tolerance_m=3.0).found, [True, True])


def test_rotated_footprint_crossing_the_ray_is_detected():
    # Centre 2.5 m to the left: axis-aligned its footprint spans y 1.6..3.4 (misses |y| <= 1);
    # turned 90 degrees it spans y 0.25..4.75 and crosses the ray.
    labels = boxes((0, 1, 15.0, 2.5, 0.0), (1, 1, 15.0, 2.5, np.pi / 2))
    front = paper(2, labels)
    np.testing.assert_array_equal(front.found, [False, True])
    np.testing.assert_allclose(front.distance_m, [0.0, 15.0 - 0.9])  # its side, 0.9 m nearer
    np.testing.assert_array_equal(corrected(2, labels, [0.0, 0.0]).found, [False, True])
    # The authors' heading-blind test misses it.
    np.testing.assert_array_equal(paper(2, labels, ignore_heading=True).found, [False, False])


def test_tolerance_zero_is_a_line():
    labels = boxes((0, 1, 20.0, 0.5, 0.0), (1, 1, 20.0, 1.0, 0.0))  # y 0.5 +- 0.9, 1.0 +- 0.9
    np.testing.assert_array_equal(paper(2, labels, tolerance_m=0.0).found, [True, False])
    np.testing.assert_array_equal(paper(2, labels, tolerance_m=1.0).found, [True, True])


def test_nearest_of_two_wins_and_behind_is_ignored():
    labels = boxes(
        (0, 1, 30.0, 0.0, 0.0),
        (0, 1, 12.0, 0.5, 0.0),
        (0, 1, -15.0, 0.0, 0.0),  # behind
        (1, 1, -15.0, 0.0, 0.0),
    )
    front = paper(2, labels)
    np.testing.assert_array_equal(front.found, [True, False])
    np.testing.assert_array_equal(front.label_index, [1, -1])
    np.testing.assert_allclose(front.distance_m, [12.0 - 2.25, 0.0])


def test_box_around_the_origin_has_distance_zero():
    labels = boxes((0, 1, 1.0, 0.0, 0.0))  # x from -1.25 to 3.25
    np.testing.assert_allclose(paper(1, labels).distance_m, [0.0])
    np.testing.assert_array_equal(paper(1, labels).found, [True])


def test_curve_radius_100_own_lane_found_only_by_corridor():
    x, y, h = on_arc(100.0, 40.0)
    labels = boxes((0, 1, x, y, h))
    assert not paper(1, labels).found[0]  # 40 m along the curve the car is ~8 m to the left
    front = corrected(1, labels, [0.01])
    assert front.found[0]
    # Its rear bumper is 40 - 2.25 m along the arc (the rear edge is normal to the arc at s = 40,
    # so its corners sit a few cm off that value).
    np.testing.assert_allclose(front.distance_m, [37.75], atol=0.05)


def test_curve_adjacent_lanes_not_picked_by_corridor():
    specs = [(0, 1, *on_arc(100.0, 25.0, +3.5)), (1, 1, *on_arc(100.0, 25.0, -3.5))]
    specs += [(2, 1, *on_arc(100.0, 20.0, 3.5)), (2, 1, *on_arc(100.0, 45.0, 0.3))]
    front = corrected(3, boxes(*specs), [0.01, 0.01, 0.01])
    np.testing.assert_array_equal(front.found, [False, False, True])
    np.testing.assert_array_equal(front.label_index, [-1, -1, 3])


def test_right_curve_mirrors_left():
    x, y, h = on_arc(100.0, 40.0)
    front = corrected(1, boxes((0, 1, x, -y, -h)), [-0.01])
    assert front.found[0]
    assert not corrected(1, boxes((0, 1, x, -y, -h)), [0.01]).found[0]


def test_corridor_range_and_quarter_turn():
    labels = boxes((0, 1, 90.0, 0.0, 0.0), (1, 1, 120.0, 0.0, 0.0))
    np.testing.assert_array_equal(corrected(2, labels, [0.0, 0.0]).found, [True, False])
    np.testing.assert_array_equal(paper(2, labels).found, [True, True])  # the paper: no limit
    # Radius 20 m: 0.4 pi R (25 m) is within the quarter turn, 0.6 pi R (38 m) is beyond it.
    near = on_arc(20.0, 0.4 * np.pi * 20.0)
    far = on_arc(20.0, 0.6 * np.pi * 20.0)
    labels = boxes((0, 1, *near), (1, 1, *far))
    np.testing.assert_array_equal(corrected(2, labels, [0.05, 0.05]).found, [True, False])


def test_non_vehicles_ignored_and_empty_frames_zero():
    labels = boxes(
        (0, 2, 5.0, 0.0, 0.0),  # pedestrian, nearer
        (0, 1, 25.0, 0.0, 0.0),
        (1, 4, 8.0, 0.0, 0.0),  # cyclist only
        (1, 3, 9.0, 0.0, 0.0),  # sign
    )
    front = paper(3, labels)
    np.testing.assert_array_equal(front.found, [True, False, False])
    np.testing.assert_array_equal(front.label_index, [1, -1, -1])
    np.testing.assert_allclose(front.distance_m, [22.75, 0.0, 0.0])
    none = corrected(2, boxes(), [0.0, 0.0])
    np.testing.assert_array_equal(none.found, [False, False])
    np.testing.assert_array_equal(none.label_index, [-1, -1])
    np.testing.assert_allclose(none.distance_m, [0.0, 0.0])


def test_slab_extent_exact_for_a_diamond():
    diamond = np.array([[[10.0, 0.0], [12.0, 2.0], [14.0, 0.0], [12.0, -2.0]]])
    nonempty, u_min, u_max = fc.slab_extent(diamond, 1.0)
    assert nonempty[0]
    np.testing.assert_allclose([u_min[0], u_max[0]], [10.0, 14.0])
    nonempty, u_min, u_max = fc.slab_extent(diamond + [0.0, 2.5], 1.0)  # y from 0.5 to 4.5
    assert nonempty[0]
    np.testing.assert_allclose([u_min[0], u_max[0]], [11.5, 12.5])  # where it crosses y = 1
    assert not fc.slab_extent(diamond + [0.0, 3.5], 1.0)[0][0]


def test_curve_entry_corridor_bends_to_the_own_lane_car():
    # The car is still on the straight (kappa 0); the lane ahead bends left on a clothoid, and
    # 60 m on it is 4 m to the left, turned 0.2 rad (c s^3 / 6 with c s^2 / 2 = 0.2).
    own = (0, 1, 60.0, 4.0, 0.2)
    right = (0, 1, 60.0 + 3.5 * np.sin(0.2), 4.0 - 3.5 * np.cos(0.2), 0.2)  # next lane right
    left = (0, 1, 60.0 - 3.5 * np.sin(0.2), 4.0 + 3.5 * np.cos(0.2), 0.2)  # next lane left
    labels = boxes(own, right, left)
    bent = corrected(1, labels, [0.0])
    np.testing.assert_array_equal(bent.label_index, [0])
    # The plain arc (a straight line here) picks the right-hand lane's car instead.
    plain = corrected(1, labels, [0.0], bend_to_heading_rad=0.0)
    np.testing.assert_array_equal(plain.label_index, [1])
    # Crossing traffic is not bent to: a car across the corridor ahead is still detected.
    crossing = corrected(1, boxes((0, 1, 30.0, 0.0, np.pi / 2)), [0.0])
    np.testing.assert_array_equal(crossing.found, [True])


def test_car_cutting_in_is_not_bent_away_when_the_others_go_straight():
    # A straight road; a car 20 m ahead turns 0.15 rad to the right into the own lane, its
    # front-right corner 0.7 m left of the axis. The own-lane car 40 m ahead and the left lane's
    # car 30 m ahead go straight: the road does not bend, so the corridor does not either.
    cut_in = (0, 1, 20.0, 1.9, -0.15)
    labels = boxes(cut_in, (0, 1, 40.0, 0.0, 0.0), (0, 1, 30.0, 3.5, 0.0))
    front = corrected(1, labels, [0.0])
    np.testing.assert_array_equal(front.label_index, [0])
    # Bent to its own heading alone (e = s dh / 3 = -1 m) the corridor would miss it.
    hit, _ = fc.corridor_hits(*labels[2:], np.zeros(3), bend_rate_per_m2=None)
    np.testing.assert_array_equal(hit, [False, True, False])


def test_road_bend_rate_is_the_median_of_the_votes():
    s_c = np.array([20.0, 40.0, 30.0, 10.0, 50.0])
    dh = np.array([-0.15, 0.0, 0.0, 0.2, 0.5])
    votes = np.array([True, True, True, True, False])
    frame = np.array([0, 0, 0, 1, 1])
    rate = fc.road_bend_rate(3, frame, s_c, dh, votes)
    np.testing.assert_allclose(rate, [0.0, 2 * 0.2 / 100.0, 0.0])  # frame 2: no votes


def test_corridor_prefilter_changes_no_result():
    rng = np.random.default_rng(7)
    n = 4000
    center = np.column_stack([rng.uniform(-30, 90, n), rng.uniform(-15, 15, n), np.zeros(n)])
    size = np.column_stack([rng.uniform(0.5, 12, n), rng.uniform(0.5, 3, n), np.ones(n)])
    heading = rng.uniform(-np.pi, np.pi, n)
    kappa = rng.choice([0.0, 1 / 80, -1 / 150, 1 / 400], n)
    rate = rng.normal(0, 2e-4, n)
    for tol in (0.0, 1.0, 2.0):
        fast = fc.corridor_hits(center, size, heading, kappa, tol, bend_rate_per_m2=rate)
        full = fc.corridor_hits(
            center, size, heading, kappa, tol, bend_rate_per_m2=rate, prefilter=False
        )
        assert fast[0].sum() > 50  # the case is not vacuous
        np.testing.assert_array_equal(fast[0], full[0])
        np.testing.assert_array_equal(fast[1], full[1])
