"""Trail geometry on hand-built cases with known answers, in several headings."""

import math

import numpy as np
import pytest

from aircraft.geometry import (
    Cone,
    aspect_deg,
    cone_excursion,
    flight_path_deg,
    in_cone,
    nose_vector,
    pursuit_angle_deg,
    range_ft,
)

HEADINGS = [0.0, 37.0, 90.0, 200.0, 315.0]


def _heading(psi_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit forward and right vectors of a level heading."""
    p = math.radians(psi_deg)
    return np.array([math.cos(p), math.sin(p), 0.0]), np.array([-math.sin(p), math.cos(p), 0.0])


def _behind(psi_deg: float, aspect: float, rng: float, up: float = 0.0) -> np.ndarray:
    """A chase position at `aspect` off the tail of a lead at the origin heading psi."""
    fwd, right = _heading(psi_deg)
    a = math.radians(aspect)
    side = math.cos(math.radians(up)) * right - math.sin(math.radians(up)) * np.array([0, 0, 1.0])
    return rng * (-math.cos(a) * fwd + math.sin(a) * side)


@pytest.mark.parametrize("psi", HEADINGS)
def test_directly_behind_abeam_ahead(psi):
    fwd, right = _heading(psi)
    lead, vel = np.zeros(3), 600 * fwd
    assert aspect_deg(lead, vel, -1000 * fwd) == pytest.approx(0.0, abs=1e-6)
    assert aspect_deg(lead, vel, 800 * right) == pytest.approx(90.0)
    assert aspect_deg(lead, vel, 500 * fwd) == pytest.approx(180.0, abs=1e-5)
    assert range_ft(lead, -1000 * fwd) == pytest.approx(1000.0)


@pytest.mark.parametrize("psi", HEADINGS)
@pytest.mark.parametrize("up", [0.0, 60.0, -45.0])
def test_cone_bounds(psi, up):
    fwd, _ = _heading(psi)
    lead, vel = np.array([100.0, -50.0, -15_000.0]), 600 * fwd
    inside = [(37.5, 1000), (30.01, 500.1), (44.99, 1499.9), (31, 1490)]
    outside = [(29.0, 1000), (46.0, 1000), (37.5, 490), (37.5, 1510), (0.0, 1000), (90, 1000)]
    for asp, rng in inside:
        assert in_cone(lead, vel, lead + _behind(psi, asp, rng, up)), (asp, rng)
    for asp, rng in outside:
        assert not in_cone(lead, vel, lead + _behind(psi, asp, rng, up)), (asp, rng)


def test_cone_excursion_measures_distance_outside():
    fwd, _ = _heading(0.0)
    vel = 600 * fwd
    assert cone_excursion(np.zeros(3), vel, _behind(0, 37.5, 1000)) == 0.0
    assert cone_excursion(np.zeros(3), vel, _behind(0, 52.5, 1000)) == pytest.approx(0.5)
    assert cone_excursion(np.zeros(3), vel, _behind(0, 37.5, 2500)) == pytest.approx(1.0)


def test_custom_cone_and_vectorised():
    cone = Cone(min_aspect_deg=10, max_aspect_deg=20, min_range_ft=100, max_range_ft=200)
    fwd, _ = _heading(90.0)
    chase = np.stack([_behind(90, 15, 150), _behind(90, 37.5, 1000)])
    lead = np.zeros((2, 3))
    vel = np.tile(600 * fwd, (2, 1))
    assert in_cone(lead, vel, chase, cone).tolist() == [True, False]
    assert aspect_deg(lead, vel, chase).shape == (2,)


@pytest.mark.parametrize("psi", HEADINGS)
def test_nose_vector_and_flight_path(psi):
    fwd, _ = _heading(psi)
    nose = nose_vector(0.3, 0.0, math.radians(psi))
    np.testing.assert_allclose(nose, fwd, atol=1e-12)
    up = nose_vector(0.0, math.radians(30), math.radians(psi))
    assert up[2] == pytest.approx(-0.5)
    assert np.linalg.norm(up) == pytest.approx(1.0)
    assert flight_path_deg(600 * up) == pytest.approx(30.0)
    assert flight_path_deg(600 * fwd) == pytest.approx(0.0)
    assert flight_path_deg(np.array([600 * fwd, 600 * nose_vector(0, -0.2, 0.0)]))[1] < 0
    assert nose_vector(np.zeros(4), 0.1, math.radians(psi)).shape == (4, 3)


@pytest.mark.parametrize("psi", HEADINGS)
def test_pursuit_angle_lead_lag_pure(psi):
    # Lead at the origin flying psi; chase 1000 ft behind, 37.5 deg off the tail on its right.
    fwd, _right = _heading(psi)
    lead, vel = np.zeros(3), 600 * fwd
    chase = _behind(psi, 37.5, 1000)
    los = (lead - chase) / np.linalg.norm(lead - chase)
    assert pursuit_angle_deg(lead, vel, chase, los) == pytest.approx(0.0, abs=1e-9)
    # Nose pointed ahead of the lead (towards where it is going) is Lead; behind it is Lag.
    ahead = (lead + 300 * fwd) - chase
    behind = (lead - 300 * fwd) - chase
    lead_angle = pursuit_angle_deg(lead, vel, chase, ahead / np.linalg.norm(ahead))
    lag_angle = pursuit_angle_deg(lead, vel, chase, behind / np.linalg.norm(behind))
    assert lead_angle > 5 and lag_angle < -5
    # The known angle: rotating the line of sight by 10 deg towards the lead's motion.
    e = fwd - (fwd @ los) * los
    e /= np.linalg.norm(e)
    nose = math.cos(math.radians(10)) * los + math.sin(math.radians(10)) * e
    assert pursuit_angle_deg(lead, vel, chase, nose) == pytest.approx(10.0)


def test_pursuit_angle_tie_when_lead_flies_along_line_of_sight():
    lead, vel = np.zeros(3), np.array([600.0, 0, 0])
    chase = np.array([-1000.0, 0, 0])
    assert pursuit_angle_deg(lead, vel, chase, np.array([0.0, 1.0, 0.0])) == 0.0
