"""Geometry: presets, derived points, scaling, and errors that name the field."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from symslide.geometry import (
    EndEffector,
    GeometryError,
    four_wheel,
    planar_two_wheel,
    preset,
    support_edges,
    three_wheel,
)


def test_presets_match_the_paper():
    ee = three_wheel()
    assert ee.n_wheels == 3 and ee.wheel_distance == 0.084 and ee.tip_height == 0.3
    np.testing.assert_allclose(np.linalg.norm(ee.contact_points[:, :2], axis=1), 0.084)
    np.testing.assert_allclose(ee.contact_points[:, 2], 0.3)
    # Inradius of the equilateral support triangle: r_d cos 60 deg.
    np.testing.assert_allclose(ee.edge_distances(), 0.042)
    planar = planar_two_wheel()
    np.testing.assert_allclose(planar.contact_points[:, 0], [-0.084, 0.084], atol=1e-15)
    assert planar.is_planar
    assert four_wheel().n_wheels == 4
    assert preset("3-wheel") == three_wheel()


def test_wheel_centres_sit_one_radius_behind_the_contact_points():
    ee = three_wheel(wheel_radius=0.03)
    np.testing.assert_allclose(ee.contact_points - ee.wheel_centres, [[0, 0, 0.03]] * 3)


def test_rolling_directions_are_tangential_unit_vectors():
    ee = three_wheel()
    r = ee.rolling_directions
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0)
    np.testing.assert_allclose(np.einsum("ij,ij->i", r, ee.contact_points), 0.0, atol=1e-15)


@given(st.floats(0.1, 10), st.floats(0.1, 10))
def test_scaling_multiplies_r_d_and_h(kr, kh):
    ee = three_wheel().scaled(wheel_distance=kr, tip_height=kh)
    assert math.isclose(ee.wheel_distance, 0.084 * kr)
    assert math.isclose(ee.tip_height, 0.3 * kh)
    assert ee.wheel_angles_deg == three_wheel().wheel_angles_deg


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(wheel_angles_deg=(90.0,)), "wheel_angles_deg"),
        (dict(wheel_distance=0.0), "wheel_distance"),
        (dict(wheel_distance=-1.0), "wheel_distance"),
        (dict(tip_height=0.0), "tip_height"),
        (dict(tip_height=float("nan")), "tip_height"),
        (dict(wheel_distance=float("inf")), "wheel_distance"),
        (dict(wheel_angles_deg=(0.0, 120.0, 120.0)), "repeated"),
        (dict(wheel_angles_deg=(0.0, 360.0, 120.0)), "repeated"),
        (dict(wheel_angles_deg=(90.0, 330.0, 210.0)), "counter-clockwise"),
        (dict(wheel_radius=0.5), "wheel_radius"),
        (dict(ft_offset="x"), "ft_offset"),
        (dict(wheel_angles_deg=(0.0, float("nan"), 200.0)), "wheel_angles_deg[1]"),
    ],
)
def test_invalid_input_names_the_field(kwargs, field):
    base = dict(wheel_distance=0.084, tip_height=0.3, wheel_angles_deg=(90.0, 210.0, 330.0))
    base.update(kwargs)
    with pytest.raises(GeometryError, match=field.replace("[", r"\[").replace("]", r"\]")):
        EndEffector(**base)


def test_collinear_points_are_rejected():
    with pytest.raises(GeometryError, match="collinear"):
        support_edges(np.array([[0, 0, 0.3], [1, 0, 0.3], [2, 0, 0.3]], float))
    with pytest.raises(GeometryError, match="shape"):
        support_edges(np.zeros((1, 3)))


def test_meta_round_trip_and_key_errors():
    ee = four_wheel(wheel_radius=0.025)
    assert EndEffector.from_meta(ee.to_meta()) == ee
    with pytest.raises(GeometryError, match="geometry.n_wheels"):
        EndEffector.from_meta({**three_wheel().to_meta(), "n_wheels": 4})
    with pytest.raises(GeometryError, match="geometry.wheel_distance: missing"):
        EndEffector.from_meta({"tip_height": 0.3, "wheel_angles_deg": [0, 180]})
    with pytest.raises(GeometryError, match="unknown key"):
        EndEffector.from_meta({**three_wheel().to_meta(), "wheels": 3})
    with pytest.raises(GeometryError, match="geometry.wheel_distance"):
        EndEffector.from_meta({**three_wheel().to_meta(), "wheel_distance": -2})


def test_planar_support_axes_pass_through_each_wheel_normal_to_the_plane():
    start, end = support_edges(planar_two_wheel().contact_points)
    axes = end - start
    np.testing.assert_allclose(np.abs(axes[:, 1]), 2.0)
    np.testing.assert_allclose(axes[:, [0, 2]], 0.0, atol=1e-15)
    np.testing.assert_allclose((start + end) / 2, planar_two_wheel().contact_points, atol=1e-15)
