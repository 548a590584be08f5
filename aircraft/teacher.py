"""A hand-written pursuit-guidance teacher: proof that the task is flyable, and a baseline."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from aircraft.frames import euler_to_dcm
from aircraft.trail_env import G_FPS2, TrailConfig, state_index

__all__ = ["Teacher", "TeacherGains"]

_DOWN = np.array((0.0, 0.0, 1.0))
_POS = state_index("pos_n", "pos_e", "pos_d")
_VEL = state_index("vel_n", "vel_e", "vel_d")
_EULER = state_index("phi", "theta", "psi")
_NZ = int(state_index("nz")[0])


@dataclass(frozen=True)
class TeacherGains:
    """Guidance and attitude gains of the teacher."""

    k_pos: float = 0.4
    """Desired closing speed towards the cone point per ft of error, 1/s."""
    k_vel: float = 0.5
    """Acceleration per ft/s of velocity error, 1/s."""
    k_dive: float = 1.0
    """Downward velocity per ft/s of along-track speed the chase lacks (dive to gain it)."""
    feedforward: float = 1.0
    """Share of the lead's estimated acceleration fed forward."""
    k_bank: float = 2.0
    """Roll-rate target per radian of bank error, 1/s."""
    max_accel_g: float = 4.0
    """Largest guidance acceleration, g."""
    max_correction_fps: float = 100.0
    """Largest velocity correction towards the cone point, ft/s."""
    max_dive_fps: float = 60.0
    """Largest descent rate spent on gaining speed, ft/s."""


def _unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-6 else fallback


class Teacher:
    """Flies towards the cone's centre point on the chase's side of the tail.

    Velocity-level guidance: the desired velocity is the lead's plus a correction towards the
    point. With the chase autothrottle (TrailConfig.chase_autothrottle) the throttle keeps the
    range, so the teacher steers across the track only. With the throttle fixed (the paper's
    setup) the chase cannot change speed at will, so the along-track part is met by trading
    height: speed it does not need goes into climbing (which drops it back and slows it), and
    speed it lacks is gained by descending. The lead's
    acceleration is fed forward. `act(info)` maps the env's `info` to an action, so that the
    teacher can label any visited state (behaviour cloning, DAgger).
    """

    def __init__(self, config: TrailConfig | None = None, gains: TeacherGains | None = None):
        self.config = config or TrailConfig()
        self.gains = gains or TeacherGains()

    def reset(self, plan: Any, lead_ic: Any, seed: int = 0) -> None:
        """Start an episode (as Planner.reset): a reactive law keeps no episode state."""

    def act(self, info: dict[str, Any]) -> np.ndarray:
        """The action for the state described by `info`."""
        cfg, k = self.config, self.gains
        lead, chase = info["lead"], info["chase"]
        p_l, v_l, e_l, nz_l = lead[_POS], lead[_VEL], lead[_EULER], lead[_NZ]
        p_c, v_c, e_c = chase[_POS], chase[_VEL], chase[_EULER]
        vhat_l = _unit(v_l, np.array((1.0, 0.0, 0.0)))
        target = self._cone_point(p_l, vhat_l, p_c)
        v_des = self._desired_velocity(v_l, vhat_l, p_c, v_c, target)
        z_l = euler_to_dcm(*e_l)[:, 2]
        a_lead = G_FPS2 * (_DOWN - nz_l * z_l)  # lift along body -z plus gravity
        a_cmd = k.feedforward * a_lead + k.k_vel * (v_des - v_c)
        a_max = k.max_accel_g * G_FPS2
        a_norm = float(np.linalg.norm(a_cmd))
        if a_norm > a_max:
            a_cmd = a_cmd * (a_max / a_norm)
        nz_want, p_want = self._lift_command(a_cmd, v_c, euler_to_dcm(*e_c)[:, 2])
        nz_cmd, p_cmd = info["cmd"]
        action = (
            (nz_want - nz_cmd) / cfg.max_delta_nz,
            (p_want - p_cmd) / cfg.max_delta_p_rps,
        )
        return np.clip(np.array(action, dtype=np.float32), -1.0, 1.0)

    def _cone_point(self, p_l: np.ndarray, vhat_l: np.ndarray, p_c: np.ndarray) -> np.ndarray:
        """The cone's centre (aspect and range) on the chase's side of the lead's tail."""
        cone = self.config.cone
        rel = p_c - p_l
        down = _unit(_DOWN - vhat_l[2] * vhat_l, np.array((0.0, 0.0, 1.0)))
        side = _unit(rel - (rel @ vhat_l) * vhat_l, np.cross(down, vhat_l))
        asp = math.radians(cone.center_aspect_deg)
        return p_l + cone.center_range_ft * (-math.cos(asp) * vhat_l + math.sin(asp) * side)

    def _desired_velocity(
        self,
        v_l: np.ndarray,
        vhat_l: np.ndarray,
        p_c: np.ndarray,
        v_c: np.ndarray,
        target: np.ndarray,
    ) -> np.ndarray:
        """A velocity of the chase's own speed that closes on the target point."""
        k = self.gains
        correction = k.k_pos * (target - p_c)
        size = float(np.linalg.norm(correction))
        if size > k.max_correction_fps:
            correction *= k.max_correction_fps / size
        want = v_l + correction
        along = float(want @ vhat_l)
        across = want - along * vhat_l
        speed = float(np.linalg.norm(v_c))
        if self.config.chase_autothrottle:  # speed is the throttle's: steer across the track
            return speed * _unit(min(along, speed) * vhat_l + across, vhat_l)
        up = _unit(vhat_l[2] * vhat_l - _DOWN, np.array((0.0, 0.0, -1.0)))  # up, across v_l
        if along > speed:  # cannot go that fast along the track: dive for speed
            across = across - min(k.k_dive * (along - speed), k.max_dive_fps) * up
            along = speed
        # Speed not needed along the track goes into climbing (a yo-yo), which also trades it
        # for height: solve |across + s up| = sqrt(speed^2 - along^2) for the climb s >= 0.
        spare_sq = speed * speed - along * along
        a_up = float(across @ up)
        a_side_sq = float(across @ across) - a_up * a_up
        if spare_sq > a_side_sq:
            climb = math.sqrt(spare_sq - a_side_sq) - a_up
            if climb > 0.0:
                across = across + climb * up
        return speed * _unit(along * vhat_l + across, vhat_l)

    def _lift_command(
        self, a_cmd: np.ndarray, v_c: np.ndarray, z_body: np.ndarray
    ) -> tuple[float, float]:
        """Load-factor and roll-rate targets that point the lift along the commanded force."""
        cfg, k = self.config, self.gains
        vhat_c = _unit(v_c, np.array((1.0, 0.0, 0.0)))
        force = a_cmd - G_FPS2 * _DOWN  # specific force the wing must make...
        force = force - (force @ vhat_c) * vhat_c  # ...across the velocity
        f_norm = float(np.linalg.norm(force))
        # Wind-axes bank reference: y0 to the right of the velocity, z0 below it.
        y0 = _unit(np.cross(_DOWN, vhat_c), np.array((0.0, 1.0, 0.0)))
        z0 = np.cross(vhat_c, y0)
        bank_now = math.atan2(-(z_body @ y0), z_body @ z0)
        nz_want = f_norm / G_FPS2
        bank_want = bank_now
        if f_norm > 1e-3:
            bank_want = math.atan2(force @ y0, -(force @ z0))
            if abs(bank_want) > math.radians(100):  # lift wanted downwards: unload, don't roll over
                bank_want, nz_want = bank_now, 0.0
        bank_err = (bank_want - bank_now + math.pi) % (2 * math.pi) - math.pi
        if nz_want > 1.0:  # pull only as far as the lift points the right way
            nz_want = 1.0 + (nz_want - 1.0) * max(0.0, math.cos(bank_err))
        lo, hi = cfg.nz_cmd_range
        p_max = cfg.p_cmd_max_rps
        return min(max(nz_want, lo), hi), min(max(k.k_bank * bank_err, -p_max), p_max)
