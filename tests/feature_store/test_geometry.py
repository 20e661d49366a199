"""Frames of reference: hand-computed rotations, inverses, footprints and arc coordinates."""

import numpy as np
import pytest

from feature_store import geometry as g


def test_heading_90_global_plus_y_is_vehicle_plus_x():
    pose = g.pose_from_yaw(np.pi / 2, [10.0, 20.0, 0.0])
    # Driving north: a northward (global +y) velocity is straight ahead in the vehicle frame.
    np.testing.assert_allclose(
        g.global_to_vehicle_direction(pose, [0.0, 5.0, 0.0]), [5, 0, 0], atol=1e-12
    )
    # The vehicle's left (+y) points west (global -x); directions ignore the translation.
    np.testing.assert_allclose(
        g.vehicle_to_global_direction(pose, [0.0, 1.0, 0.0]), [-1, 0, 0], atol=1e-12
    )


def test_points_use_translation_and_round_trip():
    pose = g.pose_from_yaw(np.pi / 2, [10.0, 20.0, 1.0])
    # 1 m ahead of a car at (10, 20) heading north is (10, 21).
    np.testing.assert_allclose(
        g.vehicle_to_global_point(pose, [1.0, 0.0, 0.0]), [10, 21, 1], atol=1e-12
    )
    np.testing.assert_allclose(
        g.global_to_vehicle_point(pose, [10.0, 21.0, 1.0]), [1, 0, 0], atol=1e-12
    )
    p = np.array([[3.0, -2.0, 0.5], [-7.0, 4.0, 2.0]])
    poses = g.pose_from_yaw(np.array([0.3, -2.0]), np.array([[1.0, 2.0, 3.0], [-5.0, 0.0, 1.0]]))
    back = g.global_to_vehicle_point(poses, g.vehicle_to_global_point(poses, p))
    np.testing.assert_allclose(back, p, atol=1e-12)


def test_invert_pose_is_the_inverse():
    pose = g.pose_from_yaw(np.array([0.7, -1.2]), np.array([[4.0, -3.0, 1.0], [0.0, 9.0, 0.0]]))
    inv = g.invert_pose(pose)
    np.testing.assert_allclose(inv @ pose, np.broadcast_to(np.eye(4), (2, 4, 4)), atol=1e-12)
    # A car at (10, 20) heading north sees the global origin 20 m behind it (x = -20) and
    # 10 m to the west, its left (y = +10).
    inv1 = g.invert_pose(g.pose_from_yaw(np.pi / 2, [10.0, 20.0, 0.0]))
    np.testing.assert_allclose(inv1[:3, 3], [-20.0, 10.0, 0.0], atol=1e-12)


def test_yaw_and_wrap():
    yaws = np.array([0.0, 1.0, -3.0, 3.1])
    np.testing.assert_allclose(g.yaw_from_pose(g.pose_from_yaw(yaws)), yaws, atol=1e-12)
    np.testing.assert_allclose(
        g.wrap_angle([np.pi, 1.5 * np.pi, -0.5]), [-np.pi, -0.5 * np.pi, -0.5]
    )


def test_box_corners_with_heading():
    corners = g.box_footprint_corners(np.array([[10.0, 0.0]]), [4.0], [2.0], [np.pi / 2])
    # Box pointing +y: front-left is at -x of the centre, front at +y.
    expected = [[[9.0, 2.0], [9.0, -2.0], [11.0, -2.0], [11.0, 2.0]]]
    np.testing.assert_allclose(corners, expected, atol=1e-12)
    axis_aligned = g.box_footprint_corners(np.array([[0.0, 0.0]]), [4.0], [2.0], [0.0])
    np.testing.assert_allclose(axis_aligned, [[[2, 1], [-2, 1], [-2, -1], [2, -1]]])


def test_sample_polygon_boundary_in_order():
    square = np.array([[[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]])
    pts = g.sample_polygon_boundary(square, 2)
    expected = [[[0, 0], [1, 0], [2, 0], [2, 1], [2, 2], [1, 2], [0, 2], [0, 1]]]
    np.testing.assert_allclose(pts, expected)
    with pytest.raises(ValueError):
        g.sample_polygon_boundary(square, 0)


def test_path_coordinates_on_a_radius_100_curve():
    kappa = 0.01
    phi = 0.4  # 40 m along the arc
    on_arc = [100 * np.sin(phi), 100 * (1 - np.cos(phi))]
    left_35 = [96.5 * np.sin(phi), 100 - 96.5 * np.cos(phi)]  # 3.5 m to the inside (left)
    s, d, ang = g.path_coordinates(np.array([on_arc, left_35]), kappa)
    np.testing.assert_allclose(s, [40.0, 40.0], atol=1e-9)
    np.testing.assert_allclose(d, [0.0, 3.5], atol=1e-9)
    np.testing.assert_allclose(ang, [0.4, 0.4], atol=1e-12)
    # A right turn mirrors the left one.
    s_r, d_r, _ = g.path_coordinates(np.array([[on_arc[0], -on_arc[1]]]), -kappa)
    np.testing.assert_allclose([s_r[0], d_r[0]], [40.0, 0.0], atol=1e-9)


def test_path_coordinates_straight_and_near_straight():
    xy = np.array([[30.0, -1.5], [-4.0, 2.0]])
    s, d, phi = g.path_coordinates(xy, 0.0)
    np.testing.assert_allclose(s, [30.0, -4.0])
    np.testing.assert_allclose(d, [-1.5, 2.0])
    np.testing.assert_allclose(phi, 0.0)
    s, d, _ = g.path_coordinates(xy, 1e-9)
    np.testing.assert_allclose(s, [30.0, -4.0], atol=1e-6)
    np.testing.assert_allclose(d, [-1.5, 2.0], atol=1e-6)
