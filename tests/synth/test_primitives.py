import numpy as np
import pytest

from synth.primitives import bounding_radius, intersect, signed_distance, surface_attributes


def test_box_hit_distance_and_face():
    half = np.array([1.0, 2.0, 3.0])
    origin = np.array([0.0, 0.0, -10.0])
    dirs = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.5, 0.0, 1.0], [0.0, 1.0, 0.0]])
    t, face = intersect("box", half, origin, dirs)
    assert t[0] == pytest.approx(7.0)
    assert t[1] == pytest.approx(3.5)  # parameter scales with the direction's length
    assert np.isinf(t[2])
    assert np.isinf(t[3])
    assert face[0] == 4  # enters through the -z face
    normals, _ = surface_attributes("box", half, origin + t[:1, None] * dirs[:1], face[:1])
    np.testing.assert_allclose(normals[0], [0, 0, -1])


def test_box_hit_from_each_side():
    half = np.array([1.0, 1.0, 1.0])
    for axis in range(3):
        for sign in (-1, 1):
            origin = np.zeros(3)
            origin[axis] = 5.0 * sign
            t, face = intersect("box", half, origin, -origin[None] / 5.0)
            assert t[0] == pytest.approx(4.0)
            assert face[0] == 2 * axis + (sign > 0)
            normal, _ = surface_attributes("box", half, origin + t[:, None] * -origin[None] / 5,
                                           face)
            assert normal[0, axis] == sign


def test_sphere_and_dome_closed_form():
    origin = np.array([0.0, 0.0, -5.0])
    dirs = np.array([[0.0, 0.0, 1.0], [0.0, 0.6, 0.8]])
    t, _ = intersect("sphere", np.full(3, 2.0), origin, dirs)
    assert t[0] == pytest.approx(3.0)
    # |o + t d| = 2 for the slanted ray: t^2 - 8t + 21 = 0 has no real root -> miss.
    assert np.isinf(t[1])
    t, _ = intersect("dome", np.full(3, 10.0), np.zeros(3), dirs)
    np.testing.assert_allclose(t, [10.0, 10.0])


def test_room_exit_and_ground():
    half = np.array([2.0, 1.0, 4.0])
    t, face = intersect("room", half, np.zeros(3), np.array([[1.0, 0, 0], [0, 0, -1.0]]))
    np.testing.assert_allclose(t, [2.0, 4.0])
    assert list(face) == [1, 4]
    normals, _ = surface_attributes("room", half, np.array([[2.0, 0, 0], [0, 0, -4.0]]), face)
    np.testing.assert_allclose(normals, [[-1, 0, 0], [0, 0, 1]])  # pointing into the room
    t, _ = intersect("ground", np.zeros(3), np.array([0.0, -1.5, 0.0]),
                     np.array([[0.0, 1.0, 1.0], [0.0, -1.0, 1.0]]))
    assert t[0] == pytest.approx(1.5)
    assert np.isinf(t[1])


def test_signed_distance_and_radius():
    half = np.array([1.0, 1.0, 1.0])
    pts = np.array([[0.0, 0, 0], [3.0, 0, 0], [2.0, 2.0, 1.0]])
    np.testing.assert_allclose(signed_distance("box", half, pts), [-1.0, 2.0, np.sqrt(2)])
    np.testing.assert_allclose(signed_distance("sphere", np.full(3, 2.0), pts[:2]), [-2.0, 1.0])
    assert bounding_radius("box", half) == pytest.approx(np.sqrt(3))
    assert bounding_radius("room", half) == np.inf


def test_unknown_shape_lists_valid_ones():
    with pytest.raises(ValueError, match="valid: box"):
        intersect("cone", np.ones(3), np.zeros(3), np.ones((1, 3)))
