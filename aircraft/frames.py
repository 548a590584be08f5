"""Rotations between ECEF, a local north-east-down (NED) frame and body axes."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ["LocalFrame", "dcm_to_euler", "euler_to_dcm", "ned_from_ecef"]


class LocalFrame(NamedTuple):
    """A NED frame fixed to the earth: p_ned = rotation @ (p_ecef - origin)."""

    origin: np.ndarray
    """ECEF position of the origin, ft."""
    rotation: np.ndarray
    """3x3 rotation taking ECEF components to NED components."""


def ned_from_ecef(lat_geod_rad: float, lon_rad: float) -> np.ndarray:
    """Rotation taking ECEF vector components to NED at a geodetic latitude and longitude."""
    sl, cl = math.sin(lat_geod_rad), math.cos(lat_geod_rad)
    so, co = math.sin(lon_rad), math.cos(lon_rad)
    return np.array(
        (
            (-sl * co, -sl * so, cl),
            (-so, co, 0.0),
            (-cl * co, -cl * so, -sl),
        )
    )


def euler_to_dcm(phi: float, theta: float, psi: float) -> np.ndarray:
    """Body-to-NED rotation of 3-2-1 Euler angles (rad): its columns are the body axes in NED."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array(
        (
            (ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp),
            (ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp),
            (-st, sf * ct, cf * ct),
        )
    )


def dcm_to_euler(dcm: np.ndarray) -> np.ndarray:
    """3-2-1 Euler angles (phi, theta, psi), rad, of a body-to-NED rotation; psi in [0, 2 pi)."""
    theta = -math.asin(max(-1.0, min(1.0, float(dcm[2, 0]))))
    phi = math.atan2(float(dcm[2, 1]), float(dcm[2, 2]))
    psi = math.atan2(float(dcm[1, 0]), float(dcm[0, 0])) % (2.0 * math.pi)
    return np.array((phi, theta, psi))
