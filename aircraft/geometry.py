"""Trail geometry as pure, vectorised functions shared by the reward, the labeler and evaluation.

Every vector argument is an array of shape (..., 3) in one local north-east-down (NED) frame:
positions in ft, velocities in ft/s. Leading dimensions broadcast.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
from annotated_types import Ge, Gt, Interval, Unit

from fieldrules import settings

__all__ = [
    "Cone",
    "aspect_deg",
    "aspect_overshoot_deg",
    "band_excursion",
    "cone_excursion",
    "flight_path_deg",
    "flight_path_rad",
    "in_cone",
    "nose_vector",
    "pursuit_angle_deg",
    "range_ft",
    "range_overshoot_ft",
]

_TINY = 1e-9


@settings
class Cone:
    """The extended-trail cone (paper appendix C.1.1): a band of aspect and range off the tail."""

    min_aspect_deg: Annotated[float, Interval(ge=0, le=180), Unit("deg")] = 30.0
    """Smallest aspect off the lead's tail, deg."""
    max_aspect_deg: Annotated[float, Interval(ge=0, le=180), Unit("deg")] = 45.0
    """Largest aspect off the lead's tail, deg."""
    min_range_ft: Annotated[float, Ge(0), Unit("ft")] = 500.0
    """Smallest range, ft."""
    max_range_ft: Annotated[float, Gt(0), Unit("ft")] = 1500.0
    """Largest range, ft."""

    def __post_init__(self) -> None:
        if not self.min_aspect_deg < self.max_aspect_deg:
            raise ValueError(
                f"Cone.min_aspect_deg ({self.min_aspect_deg}) must be below "
                f"max_aspect_deg ({self.max_aspect_deg})"
            )
        if not self.min_range_ft < self.max_range_ft:
            raise ValueError(
                f"Cone.min_range_ft ({self.min_range_ft}) must be below "
                f"max_range_ft ({self.max_range_ft})"
            )

    @property
    def center_aspect_deg(self) -> float:
        """Aspect at the middle of the band."""
        return 0.5 * (self.min_aspect_deg + self.max_aspect_deg)

    @property
    def center_range_ft(self) -> float:
        """Range at the middle of the band."""
        return 0.5 * (self.min_range_ft + self.max_range_ft)


# Written with array methods rather than np.sum/np.clip: the env calls these on single (3,)
# vectors every step, where numpy's function wrappers cost more than the arithmetic.
def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt((v * v).sum(-1))


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a * b).sum(-1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(_norm(v), _TINY)[..., None]


def range_ft(lead_pos: np.ndarray, chase_pos: np.ndarray) -> np.ndarray:
    """Distance between the aircraft, ft."""
    return _norm(np.asarray(chase_pos) - np.asarray(lead_pos))


def aspect_deg(lead_pos: np.ndarray, lead_vel: np.ndarray, chase_pos: np.ndarray) -> np.ndarray:
    """Angle off the lead's tail, deg in [0, 180]: 0 directly behind, 90 abeam, 180 ahead.

    The angle between the lead-to-chase vector and -lead_vel. Ties: coincident aircraft or a
    lead at rest give 90 (no defined tail).
    """
    rel = np.asarray(chase_pos) - np.asarray(lead_pos)
    tail = -np.asarray(lead_vel, dtype=float)
    # |rel . tail| <= |rel| |tail|, so the dot is exactly 0 wherever the denominator is.
    denom = np.sqrt(_dot(rel, rel) * _dot(tail, tail))
    cos = _dot(rel, tail) / np.maximum(denom, _TINY)
    return np.degrees(np.arccos(cos.clip(-1.0, 1.0)))


def in_cone(
    lead_pos: np.ndarray, lead_vel: np.ndarray, chase_pos: np.ndarray, cone: Cone = Cone()
) -> np.ndarray:
    """True where the chase is inside the cone; the bounds themselves count as inside."""
    return cone_excursion(lead_pos, lead_vel, chase_pos, cone) == 0.0


def cone_excursion(
    lead_pos: np.ndarray, lead_vel: np.ndarray, chase_pos: np.ndarray, cone: Cone = Cone()
) -> np.ndarray:
    """How far outside the cone the chase is, as a fraction of the band: 0 inside.

    max(aspect overshoot / aspect band width, range overshoot / range band width), so that an
    excursion of 1 is one band width outside in the worse of the two coordinates.
    """
    return band_excursion(
        aspect_deg(lead_pos, lead_vel, chase_pos), range_ft(lead_pos, chase_pos), cone
    )


def aspect_overshoot_deg(asp: np.ndarray, cone: Cone = Cone()) -> np.ndarray:
    """Degrees outside the cone's aspect band (negative inside: the margin to the nearer bound)."""
    return np.maximum(cone.min_aspect_deg - asp, asp - cone.max_aspect_deg)


def range_overshoot_ft(rng: np.ndarray, cone: Cone = Cone()) -> np.ndarray:
    """Feet outside the cone's range band (negative inside: the margin to the nearer bound)."""
    return np.maximum(cone.min_range_ft - rng, rng - cone.max_range_ft)


def band_excursion(asp: np.ndarray, rng: np.ndarray, cone: Cone = Cone()) -> np.ndarray:
    """`cone_excursion` from an aspect (deg) and a range (ft) already computed."""
    asp_out = aspect_overshoot_deg(asp, cone)
    rng_out = range_overshoot_ft(rng, cone)
    width_a = cone.max_aspect_deg - cone.min_aspect_deg
    width_r = cone.max_range_ft - cone.min_range_ft
    return np.maximum(0.0, np.maximum(asp_out / width_a, rng_out / width_r))


def nose_vector(phi: np.ndarray, theta: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Unit body x-axis in NED from 3-2-1 Euler angles (rad): (cos t cos p, cos t sin p, -sin t).

    Roll does not move the nose; phi is accepted so that callers pass the full attitude.
    """
    _, theta, psi = np.broadcast_arrays(
        np.asarray(phi, dtype=float), np.asarray(theta, dtype=float), np.asarray(psi, dtype=float)
    )
    ct = np.cos(theta)
    return np.stack((ct * np.cos(psi), ct * np.sin(psi), -np.sin(theta)), axis=-1)


def pursuit_angle_deg(
    lead_pos: np.ndarray, lead_vel: np.ndarray, chase_pos: np.ndarray, chase_nose: np.ndarray
) -> np.ndarray:
    """Signed pursuit angle, deg in (-180, 180]: > 0 Lead pursuit, < 0 Lag, 0 pure pursuit.

    With l = unit(lead_pos - chase_pos) the line of sight and e = unit(v_L - (v_L . l) l) the
    lead's direction of motion across it, the angle is atan2(nose . e, nose . l): the nose's
    bearing from the line of sight, measured in the plane of l and e, positive towards where the
    lead is going. Ties: exactly 0 counts as Lag downstream (`concept_lead` is angle > 0); when
    the lead flies along the line of sight (e undefined) the angle is 0.
    """
    los = _unit(np.asarray(lead_pos) - np.asarray(chase_pos))
    vhat = _unit(np.asarray(lead_vel, dtype=float))
    across = vhat - _dot(vhat, los)[..., None] * los
    across_norm = _norm(across)
    e = across / np.maximum(across_norm, _TINY)[..., None]
    nose = np.asarray(chase_nose, dtype=float)
    angle = np.degrees(np.arctan2(_dot(nose, e), _dot(nose, los)))
    return np.where(across_norm > 1e-6, angle, 0.0)


def flight_path_rad(vel: np.ndarray, speed: np.ndarray | float | None = None) -> np.ndarray:
    """Flight-path angle asin(-v_down / speed), rad: > 0 climbing, 0 at rest.

    speed defaults to |vel|; the env passes the airspeed it observes.
    """
    vel = np.asarray(vel, dtype=float)
    speed = _norm(vel) if speed is None else np.asarray(speed, dtype=float)
    return np.arcsin((-vel[..., 2] / np.maximum(speed, _TINY)).clip(-1.0, 1.0))


def flight_path_deg(vel: np.ndarray) -> np.ndarray:
    """`flight_path_rad` of vel in degrees."""
    return np.degrees(flight_path_rad(vel))
