"""A hand-written pursuit-guidance teacher: proof that the task is flyable, and a baseline."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from aircraft.frames import euler_to_dcm
from aircraft.trail_env import G_FPS2, TrailConfig

__all__ = ["Teacher", "TeacherGains"]

_DOWN = np.array((0.0, 0.0, 1.0))


@dataclass(frozen=True)
class TeacherGains:
    """Guidance and attitude gains of the teacher."""

    omega: float = 0.25
    """Natural frequency of the position loop towards the cone point, rad/s."""
    zeta: float = 1.0
    """Damping of the position loop."""
    feedforward: float = 1.0
    """Share of the lead's estimated acceleration fed forward."""
    k_bank: float = 2.0
    """Roll-rate target per radian of bank error, 1/s."""
    max_accel_g: float = 4.0
    """Largest guidance acceleration, g."""
    k_energy: float = 0.0
    """Elevation of the cone point below the lead per unit of range error, rad."""
    range_lead_s: float = 3.0
    """Range rate look-ahead in the range error, s."""
    max_elevation_deg: float = 70.0
    """Largest elevation of the cone point around the tail, deg."""


class Teacher:
    """Tracks the point at the cone's centre nearest the chase, with the lead's acceleration fed forward.

    `act(info)` maps the env's `info` (states of both aircraft and the current commands) to an
    action, so that it can label any visited state (behaviour cloning, DAgger).
    """

    def __init__(self, config: TrailConfig | None = None, gains: TeacherGains | None = None):
        self.config = config or TrailConfig()
        self.gains = gains or TeacherGains()

    def act(self, info: dict[str, Any]) -> np.ndarray:
        """The action for the state described by `info`."""
        cfg, k = self.config, self.gains
        lead, chase = info["lead"], info["chase"]
        nz_cmd, p_cmd = info["cmd"]
        p_l, v_l, e_l, nz_l = lead[0:3], lead[3:6], lead[6:9], lead[11]
        p_c, v_c, e_c = chase[0:3], chase[3:6], chase[6:9]
        # The cone point: the centre aspect and range, on the chase's side of the tail, placed
        # below the lead when the chase must close (lower is faster at equal energy) and above
        # it when the chase must open: fixed throttle leaves altitude as the speed control.
        vhat_l = v_l / max(np.linalg.norm(v_l), 1e-6)
        rel = p_c - p_l
        rng = max(np.linalg.norm(rel), 1e-6)
        down = _DOWN - vhat_l[2] * vhat_l
        down /= max(np.linalg.norm(down), 1e-6)
        side = rel - (rel @ vhat_l) * vhat_l
        side_norm = np.linalg.norm(side)
        side = side / side_norm if side_norm > 1e-6 else np.cross(down, vhat_l)
        range_rate = (rel @ (v_c - v_l)) / rng
        range_err = (rng - cfg.cone.center_range_ft + k.range_lead_s * range_rate) / 500.0
        limit = math.radians(k.max_elevation_deg)
        elevation = min(max(k.k_energy * range_err, -limit), limit)
        side = math.cos(elevation) * side + math.sin(elevation) * down
        side /= max(np.linalg.norm(side), 1e-6)
        asp = math.radians(cfg.cone.center_aspect_deg)
        target = p_l + cfg.cone.center_range_ft * (-math.cos(asp) * vhat_l + math.sin(asp) * side)
        # Lead's acceleration: lift along its body -z plus gravity (thrust and drag cancel).
        z_l = euler_to_dcm(*e_l)[:, 2]
        a_lead = G_FPS2 * (_DOWN - nz_l * z_l)
        a_cmd = (
            k.feedforward * a_lead
            + k.omega**2 * (target - p_c)
            + 2 * k.zeta * k.omega * (v_l - v_c)
        )
        a_max = k.max_accel_g * G_FPS2
        a_norm = np.linalg.norm(a_cmd)
        if a_norm > a_max:
            a_cmd *= a_max / a_norm
        # Specific force the wing must make, across the velocity.
        vhat_c = v_c / max(np.linalg.norm(v_c), 1e-6)
        force = a_cmd - G_FPS2 * _DOWN
        force -= (force @ vhat_c) * vhat_c
        f_norm = np.linalg.norm(force)
        # Wind-axes bank reference: y0 to the right of the velocity, z0 below it.
        y0 = np.cross(_DOWN, vhat_c)
        y0 /= max(np.linalg.norm(y0), 1e-6)
        z0 = np.cross(vhat_c, y0)
        z_c = euler_to_dcm(*e_c)[:, 2]
        bank_now = math.atan2(-(z_c @ y0), z_c @ z0)
        nz_want = f_norm / G_FPS2
        if f_norm > 1e-3:
            bank_want = math.atan2(force @ y0, -(force @ z0))
            if abs(bank_want) > math.radians(100):  # push rather than roll inverted
                bank_want -= math.copysign(math.pi, bank_want)
                nz_want = -nz_want
        else:
            bank_want = bank_now
        bank_err = (bank_want - bank_now + math.pi) % (2 * math.pi) - math.pi
        # Pull only as far as the lift points the right way.
        nz_want = 1.0 + (nz_want - 1.0) * max(0.0, math.cos(bank_err)) if nz_want > 1 else nz_want
        p_want = k.k_bank * bank_err
        lo, hi = cfg.nz_cmd_range
        nz_want = min(max(nz_want, lo), hi)
        p_want = min(max(p_want, -cfg.p_cmd_max_rps), cfg.p_cmd_max_rps)
        action = (
            (nz_want - nz_cmd) / cfg.max_delta_nz,
            (p_want - p_cmd) / cfg.max_delta_p_rps,
        )
        return np.clip(np.array(action, dtype=np.float32), -1.0, 1.0)
