"""The planner's point-mass chase, compiled: one model step and the candidates' cost over a horizon.

Numba compiles both (cached on disk beside this file), because the search flies hundreds of
candidates for a hundred steps at every decision: per-candidate scalar loops in machine code
beat the same model vectorised in numpy, whose per-step array overhead dominates at these
sizes (docs/results.md, "Measured design choices").

A state is a float64 vector laid out as `STATE`; `Dynamics` and `CostWeights` are plain float
vectors built by `aircraft.planner` from its frozen configs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["COST", "DYNAMICS", "STATE", "horizon_costs", "step"]

STATE = (
    "pos_n",
    "pos_e",
    "pos_d",
    "speed",
    "gamma",
    "psi",
    "phi",
    "nz",
    "nz_rate",
    "p",
    "nz_cmd",
    "p_cmd",
)
"""Layout of a model state: NED position ft, speed ft/s, flight-path, heading and bank rad,
load factor g and its rate g/s, roll rate rad/s, and the env's two command integrators."""
DYNAMICS = (
    "max_delta_nz",
    "nz_cmd_low",
    "nz_cmd_high",
    "max_delta_p",
    "p_cmd_max",
    "roll_lag",
    "nz_wn",
    "nz_zeta",
    "thrust",
    "induced",
    "substeps",
    "agent_hz",
    "g",
    "k_bank",
    "autothrottle",
    "throttle_gain",
    "throttle_accel_low",
    "throttle_accel_high",
    "at_k_range",
    "at_max_offset",
    "center_range",
)
"""Layout of the dynamics vector (TrailConfig's command limits and chase autothrottle,
ChaseModel, the bank law)."""
COST = (
    "min_aspect",
    "max_aspect",
    "min_range",
    "max_range",
    "w_outside",
    "w_excursion",
    "w_center",
    "w_action",
    "w_floor",
    "w_energy",
    "floor_ft",
    "alt_ref",
)
"""Layout of the cost vector: the (shrunk) cone, PlannerConfig's weights, the altitude floor
and the frame's origin height (altitude = alt_ref - pos_d)."""

_N, _E, _D, _V, _GAM, _PSI, _PHI, _NZ, _NZR, _P, _NZC, _PC = range(len(STATE))


@njit(cache=True)
def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


@njit(cache=True)
def _clip(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


@njit(cache=True)
def knot_action(s: np.ndarray, nz_target: float, bank_target: float, dyn: np.ndarray):
    """The env action that steers the commands towards a knot's (nz, bank) targets."""
    p_want = _clip(dyn[13] * _wrap(bank_target - s[_PHI]), -dyn[4], dyn[4])
    return (
        _clip((nz_target - s[_NZC]) / dyn[0], -1.0, 1.0),
        _clip((p_want - s[_PC]) / dyn[3], -1.0, 1.0),
    )


@njit(cache=True)
def speed_target(
    s: np.ndarray, lead_speed: float, lead_energy: float, rng: float, alt: float, dyn: np.ndarray
) -> float:
    """The env's chase autothrottle speed (TrailEnv._chase_speed_target) for this state."""
    v = math.sqrt(max(2 * dyn[12] * (lead_energy - alt), 0.0)) + dyn[18] * (rng - dyn[20])
    return _clip(v, lead_speed - dyn[19], lead_speed + dyn[19])


@njit(cache=True)
def step(s: np.ndarray, a_pitch: float, a_roll: float, dyn: np.ndarray, v_target: float) -> None:
    """Advance state s in place by one agent step under the env action (a_pitch, a_roll);
    v_target is the autothrottle's speed when the dynamics have one (ignored otherwise)."""
    s[_NZC] = _clip(s[_NZC] + a_pitch * dyn[0], dyn[1], dyn[2])
    s[_PC] = _clip(s[_PC] + a_roll * dyn[3], -dyn[4], dyn[4])
    s[_P] += dyn[5] * (s[_PC] - s[_P])
    substeps = int(dyn[10])
    h = 1.0 / (dyn[11] * substeps)
    wn, zeta, g = dyn[6], dyn[7], dyn[12]
    for _ in range(substeps):
        acc = wn * wn * (s[_NZC] - s[_NZ]) - 2 * zeta * wn * s[_NZR]
        s[_NZR] += h * acc
        s[_NZ] += h * s[_NZR]
        s[_PHI] = _wrap(s[_PHI] + h * s[_P])
        cg, sg = math.cos(s[_GAM]), math.sin(s[_GAM])
        v = max(s[_V], 100.0)
        # With the autothrottle, the throttle chases v_target within its authority.
        thrust = _clip(dyn[15] * (v_target - s[_V]), dyn[16], dyn[17]) if dyn[14] > 0.0 else dyn[8]
        s[_V] += h * (-g * sg + thrust - dyn[9] * s[_NZ] ** 2)
        s[_GAM] += h * g / v * (s[_NZ] * math.cos(s[_PHI]) - cg)
        s[_PSI] += h * g * s[_NZ] * math.sin(s[_PHI]) / (v * max(cg, 1e-3))
        s[_N] += h * v * cg * math.cos(s[_PSI])
        s[_E] += h * v * cg * math.sin(s[_PSI])
        s[_D] -= h * v * sg


@njit(cache=True)
def horizon_costs(
    state0: np.ndarray,
    knots: np.ndarray,
    per_knot: int,
    lead_pos: np.ndarray,
    lead_vel: np.ndarray,
    lead_energy: np.ndarray,
    dyn: np.ndarray,
    w: np.ndarray,
) -> np.ndarray:
    """Each candidate's cost: knots (n, K, 2) of (nz, bank) targets, each held per_knot steps,
    flown from state0 against the lead's positions, velocities and specific energies at the
    next steps."""
    n, n_knots, steps = knots.shape[0], knots.shape[1], lead_pos.shape[0]
    min_a, max_a, min_r, max_r = w[0], w[1], w[2], w[3]
    width_a, width_r = max_a - min_a, max_r - min_r
    mid_a, mid_r = 0.5 * (min_a + max_a), 0.5 * (min_r + max_r)
    lead_speed = np.empty(steps)
    for k in range(steps):
        lead_speed[k] = max(
            math.sqrt(lead_vel[k, 0] ** 2 + lead_vel[k, 1] ** 2 + lead_vel[k, 2] ** 2), 1e-6
        )
    out = np.empty(n)
    s = np.empty(state0.shape[0])
    for i in range(n):
        s[:] = state0
        cost = 0.0
        rng = math.sqrt(
            (s[_N] - lead_pos[0, 0]) ** 2
            + (s[_E] - lead_pos[0, 1]) ** 2
            + (s[_D] - lead_pos[0, 2]) ** 2
        )
        for k in range(steps):
            kk = min(k // per_knot, n_knots - 1)
            a0, a1 = knot_action(s, knots[i, kk, 0], knots[i, kk, 1], dyn)
            v_t = (
                speed_target(s, lead_speed[k], lead_energy[k], rng, w[11] - s[_D], dyn)
                if dyn[14] > 0.0
                else 0.0
            )
            step(s, a0, a1, dyn, v_t)
            rn, re, rd = s[_N] - lead_pos[k, 0], s[_E] - lead_pos[k, 1], s[_D] - lead_pos[k, 2]
            rng = math.sqrt(rn * rn + re * re + rd * rd)
            along = (rn * lead_vel[k, 0] + re * lead_vel[k, 1] + rd * lead_vel[k, 2]) / lead_speed[
                k
            ]
            asp = math.degrees(math.acos(_clip(-along / max(rng, 1e-6), -1.0, 1.0)))
            excursion = max(
                0.0,
                (min_a - asp) / width_a,
                (asp - max_a) / width_a,
                (min_r - rng) / width_r,
                (rng - max_r) / width_r,
            )
            d_asp, d_rng = (asp - mid_a) / (0.5 * width_a), (rng - mid_r) / (0.5 * width_r)
            floor = max(w[10] - (w[11] - s[_D]), 0.0) / 100.0
            cost += (
                w[4] * (excursion > 0.0)
                + w[5] * excursion * excursion
                + w[6] * (d_asp * d_asp + d_rng * d_rng)
                + w[7] * (a0 * a0 + a1 * a1)
                + w[8] * floor
            )
        energy = w[11] - s[_D] + s[_V] ** 2 / (2 * dyn[12])
        out[i] = cost + w[9] * max(lead_energy[steps - 1] - energy, 0.0)
    return out
