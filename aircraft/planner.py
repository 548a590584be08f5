"""A privileged lookahead teacher: MPPI over a point-mass chase against the lead's known future.

The lead's flight does not depend on the chase: its plan is data and its autopilot is
deterministic. `LeadForecast` flies a twin of the lead through the plan once per episode, from
the same initial condition, and so knows where the lead will be at every later step. `Planner`
then chooses the chase's next action by model-predictive control over `ChaseModel`, a fast
point mass whose load factor and roll rate follow the env's command integrators with lags
fitted to JSBSim's F-16 under the project's control laws. Sampling-based (MPPI); the
candidates' rollouts and costs are compiled (aircraft.point_mass).

The planner sees the two aircraft's current states, the commands and the lead's plan, nothing
else. It is a teacher only: the student learns from the env's observations.
"""

from __future__ import annotations

import math
from dataclasses import field, replace
from typing import Annotated, Any, Literal

import numpy as np
from annotated_types import Ge, Gt, Interval, Lt, Unit

from aircraft import point_mass
from aircraft.f16 import F16, InitialCondition
from aircraft.geometry import Cone
from aircraft.lead import LeadAutopilot, Segment
from aircraft.teacher import Teacher
from aircraft.trail_env import G_FPS2, LEAD_GAINS, STATE_NAMES, TrailConfig, state_index
from fieldrules import Free, StrictSpan, settings

__all__ = ["COACHES", "GUIDES", "ChaseModel", "LeadForecast", "Planner", "PlannerConfig"]

GUIDES = ("fixed_throttle", "task")
"""The reactive laws the planner can centre its samples on (PlannerConfig.guide)."""
COACHES = ("teacher", "planner")
"""The privileged policies that can fly alone and label states: the reactive Teacher, the Planner."""

_POS = state_index("pos_n", "pos_e", "pos_d")
_VEL = state_index("vel_n", "vel_e", "vel_d")
_EULER = state_index("phi", "theta", "psi")
_NZ = int(state_index("nz")[0])
_ALT = int(state_index("alt_ft")[0])


@settings
class ChaseModel:
    """A point mass flying the env's commands: nz a second-order lag, roll rate a first-order
    lag, speed from a fitted thrust-minus-drag law at the fixed throttle (or, with the env's
    chase autothrottle, a throttle that chases the autothrottle's speed within its authority)."""

    nz_wn: Annotated[float, Gt(0), Unit("rad/s")] = 6.0
    """Natural frequency of the load factor's response to its target, rad/s."""
    nz_zeta: Annotated[float, Gt(0)] = 0.6
    """Damping ratio of that response."""
    roll_lag: Annotated[float, Gt(0), Unit("s")] = 0.6
    """Share of the roll-rate error closed per agent step (0.1 s)."""
    thrust: Annotated[float, Free()] = 2.27
    """Along-track acceleration at nz = 0 (thrust minus zero-lift drag), ft/s^2."""
    induced: Annotated[float, Free()] = 1.23
    """Induced-drag coefficient: deceleration per g^2 of load factor, ft/s^2."""
    throttle_gain: Annotated[float, Gt(0)] = 1.5
    """With the chase autothrottle: along-track acceleration per ft/s of speed error, 1/s (the
    autothrottle's throttle gain times the thrust per unit throttle)."""
    throttle_accel: tuple[
        Annotated[float, Lt(0), Unit("ft/s^2")], Annotated[float, Gt(0), Unit("ft/s^2")]
    ] = (
        -15.0,
        10.0,
    )
    """With the chase autothrottle: the throttle's authority, ft/s^2 of along-track
    acceleration at idle and at military power (thrust minus zero-lift drag)."""
    substeps: Annotated[int, Ge(1)] = 2
    """Integration steps per agent step."""


@settings
class PlannerConfig:
    """The planner's search and its cost."""

    horizon_s: Annotated[float, Gt(0), Unit("s")] = 10.0
    """How far ahead each candidate is flown, s."""
    knot_s: Annotated[float, Gt(0), Unit("s")] = 1.0
    """Spacing of the control knots (nz and bank targets held between them), s."""
    samples: Annotated[int, Ge(2)] = 256
    """Candidate sequences per decision."""
    teacher_share: Annotated[float, Interval(ge=0, le=1)] = 0.5
    """Share of the samples drawn around the reactive teacher's plan (the rest around the
    previous decision's)."""
    guide: Literal[GUIDES] = "fixed_throttle"
    """The reactive law whose plan centres teacher_share of the samples: `fixed_throttle`, the
    teacher's law for the paper's fixed throttle (it also trades height for range, a yo-yo)
    whatever the task's throttle, or `task`, the teacher of the task as it is. `fixed_throttle`
    holds the cone better on the hand-written plans (docs/results.md, "Measured design
    choices")."""
    teacher_refresh_s: Annotated[float, Gt(0), Unit("s")] = 1.0
    """How often the teacher's plan is flown afresh on the model, s (reused, shifted, between)."""
    nz_sigma: Annotated[float, Ge(0), Unit("g")] = 1.0
    """Sampling spread of the nz targets, g."""
    bank_sigma_deg: Annotated[float, Ge(0), Unit("deg")] = 25.0
    """Sampling spread of the bank targets, deg."""
    temperature: Annotated[float, Gt(0)] = 0.05
    """MPPI temperature, as a share of the spread of the candidates' costs."""
    nz_range: StrictSpan[float] = (0.0, 6.5)
    """Load-factor targets the planner may ask for, g (negative g is outside the model)."""
    k_bank: Annotated[float, Ge(0)] = 2.0
    """Roll-rate target per radian of bank error, 1/s (the low-level law, as the teacher's)."""
    shrink: Annotated[float, Interval(ge=0, lt=1)] = 0.15
    """Share of each band's half-width the planner keeps clear of the cone's edges."""
    w_outside: Annotated[float, Ge(0)] = 1.0
    """Cost per step outside the (shrunk) cone."""
    w_excursion: Annotated[float, Ge(0)] = 4.0
    """Cost per step per squared excursion (in half band widths)."""
    w_center: Annotated[float, Ge(0)] = 0.05
    """Cost per step per squared distance from the cone's centre (half band widths)."""
    w_action: Annotated[float, Ge(0)] = 0.01
    """Cost per step per squared action."""
    w_energy: Annotated[float, Ge(0)] = 0.002
    """Terminal cost per ft of specific-energy deficit to the lead."""
    w_floor: Annotated[float, Ge(0)] = 1.0
    """Cost per step per 100 ft below the altitude floor."""
    seed: Annotated[int, Ge(0)] = 0
    """Seed of the sampling noise (one stream per episode: seed + episode seed)."""
    model: ChaseModel = field(default_factory=ChaseModel)
    """The chase model the candidates are flown on."""

    def __post_init__(self) -> None:
        if not self.knot_s <= self.horizon_s:
            raise ValueError(
                f"PlannerConfig.knot_s = {self.knot_s!r}: must be <= horizon_s ({self.horizon_s!r})"
            )

    def steps(self, agent_hz: int) -> int:
        """Agent steps in the horizon."""
        return max(1, round(self.horizon_s * agent_hz))

    def knot_steps(self, agent_hz: int) -> int:
        """Agent steps per control knot."""
        return max(1, round(self.knot_s * agent_hz))

    def knots(self, agent_hz: int) -> int:
        """Control knots in the horizon."""
        return math.ceil(self.steps(agent_hz) / self.knot_steps(agent_hz))


class LeadForecast:
    """The lead's whole flight, known ahead: a twin flown through the plan from the lead's
    initial condition, exactly as the env flies the lead."""

    def __init__(self, config: TrailConfig) -> None:
        self.config = config
        self.twin = F16(config.sim_hz, LEAD_GAINS)
        self.pos = np.zeros((0, 3))
        self.vel = np.zeros((0, 3))
        self.energy = np.zeros(0)

    def fly(self, plan: tuple[Segment, ...], ic: InitialCondition, steps: int) -> None:
        """Fly the twin for `steps` agent steps; positions and velocities in the env's frame."""
        cfg, dt = self.config, 1.0 / self.config.agent_hz
        twin = self.twin
        twin.reset(ic, throttle_margin=cfg.lead_throttle_margin, autothrottle=cfg.lead_autothrottle)
        autopilot = LeadAutopilot(plan)
        autopilot.reset(ic.alt_ft)
        frame = twin.local_frame()
        pos, vel, energy = [], [], []

        def targets(t_s: float) -> None:
            phi, gamma = autopilot.targets(
                t_s, twin.value("position/h-sl-ft"), twin.value("velocities/vt-fps"), dt
            )
            twin.set_attitude_targets(phi, gamma)

        targets(0.0)  # as TrailEnv.reset
        for k in range(steps + 1):
            s = twin.state(frame)
            pos.append(s.pos)
            vel.append(s.vel)
            energy.append(s.alt_ft + s.vt_fps**2 / (2 * G_FPS2))
            targets(k * dt)  # as TrailEnv.step, before the aircraft run
            if not twin.run(cfg.substeps):
                break
        self.pos, self.vel, self.energy = np.array(pos), np.array(vel), np.array(energy)

    def window(self, step: int, length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The lead's position, velocity and specific energy at steps step+1 .. step+length
        (the last known state repeated past the end of the forecast)."""
        idx = np.minimum(np.arange(step + 1, step + 1 + length), len(self.pos) - 1)
        return self.pos[idx], self.vel[idx], self.energy[idx]


class Planner:
    """MPPI over ChaseModel against the lead's forecast; `act(info)` like the Teacher's.

    Call `reset(plan, lead_ic, seed)` at the start of each episode (what `TrailEnv.reset` drew:
    `env.plan`, `env.lead_ic`). `fallbacks` counts the decisions where no candidate stayed
    finite and the reactive teacher's action was used instead.
    """

    def __init__(self, env_config: TrailConfig | None = None, config: PlannerConfig | None = None):
        self.env_config = env_config or TrailConfig()
        self.config = config or PlannerConfig()
        self.teacher = Teacher(self.env_config)
        guide_task = self.env_config
        if self.config.guide == "fixed_throttle":
            guide_task = replace(guide_task, chase_autothrottle=False)
        self.guide = Teacher(guide_task)
        self.forecast = LeadForecast(self.env_config)
        self.fallbacks = 0
        self.decisions = 0
        self._rng = np.random.default_rng(self.config.seed)
        self._mean: np.ndarray | None = None  # the last decision's knots, advanced one
        self._teacher_plan: tuple[int, np.ndarray] | None = None  # (step flown, knots)
        self._dynamics = _dynamics(self.env_config, self.config)
        self._weights = _weights(self.env_config, self.config)

    def reset(self, plan: tuple[Segment, ...], lead_ic: InitialCondition, seed: int = 0) -> None:
        """Forecast the lead's flight and start a new episode's search."""
        cfg = self.env_config
        self.forecast.fly(plan, lead_ic, cfg.max_steps + self.config.steps(cfg.agent_hz))
        self._rng = np.random.default_rng([self.config.seed, seed])
        self._mean = self._teacher_plan = None
        self.fallbacks = self.decisions = 0

    # ----------------------------------------------------------- decision
    def act(self, info: dict[str, Any]) -> np.ndarray:
        """The action for the state described by the env's `info`.

        Knots count from the decision, and the next decision's warm start is this one's plan
        advanced by a whole knot, so that it leads the maneuver by a knot (better than knots
        held at fixed times: docs/results.md, "Measured design choices").
        """
        self.decisions += 1
        step = round(info["t_s"] * self.env_config.agent_hz)
        chase, (nz_cmd, p_cmd) = info["chase"], info["cmd"]
        candidates = self._sample(self._teacher_knots(info, step))
        cost = self._rollout(chase, nz_cmd, p_cmd, candidates, step)
        finite = np.isfinite(cost)
        if not finite.any():
            self.fallbacks += 1
            self._mean = None
            return self.teacher.act(info)
        cost = np.where(finite, cost, np.inf)
        spread = max(float(np.ptp(cost[finite])), 1e-9)
        weights = np.exp(-(cost - cost[finite].min()) / (self.config.temperature * spread))
        weights /= weights.sum()
        mean = np.tensordot(weights, candidates, axes=1)
        self._mean = np.concatenate([mean[1:], mean[-1:]])
        return self._first_action(chase, nz_cmd, p_cmd, mean[0])

    def _first_action(self, chase: np.ndarray, nz_cmd: float, p_cmd: float, knot: np.ndarray):
        cfg = self.env_config
        nz_t, bank_t = float(knot[0]), float(knot[1])
        p_want = np.clip(
            self.config.k_bank * _wrap(bank_t - chase[_EULER][0]),
            -cfg.p_cmd_max_rps,
            cfg.p_cmd_max_rps,
        )
        action = ((nz_t - nz_cmd) / cfg.max_delta_nz, (p_want - p_cmd) / cfg.max_delta_p_rps)
        return np.clip(np.array(action, dtype=np.float32), -1.0, 1.0)

    def _sample(self, teacher_knots: np.ndarray) -> np.ndarray:
        """(samples, knots, 2) candidate (nz, bank) targets: around the teacher's plan and
        around the previous decision's, with both centres themselves among them."""
        pc = self.config
        n_teacher = round(pc.samples * pc.teacher_share)
        centres = np.empty((pc.samples, *teacher_knots.shape))
        centres[:n_teacher] = teacher_knots
        centres[n_teacher:] = teacher_knots if self._mean is None else self._mean
        sigma = np.array((pc.nz_sigma, math.radians(pc.bank_sigma_deg)))
        noise = self._rng.standard_normal(centres.shape) * sigma
        noise[0] = 0.0
        if n_teacher < pc.samples:
            noise[n_teacher] = 0.0
        out = centres + noise
        out[..., 0] = np.clip(out[..., 0], *pc.nz_range)
        out[..., 1] = _wrap(out[..., 1])
        return out

    def _teacher_knots(self, info: dict[str, Any], step: int) -> np.ndarray:
        """The reactive teacher's (nz, bank) plan over the horizon: one candidate path the
        search starts from. Flown afresh every teacher_refresh_s; between, the last one is reused with
        its knots shifted to the nearest times (the plan changes little within a knot, and
        flying the teacher's Python law is most of a decision's cost)."""
        hz = self.env_config.agent_hz
        per_knot = self.config.knot_steps(hz)
        refresh = max(1, round(self.config.teacher_refresh_s * hz))
        if self._teacher_plan is None or step - self._teacher_plan[0] >= refresh:
            self._teacher_plan = (step, self._fly_teacher(info, step))
        shift = round((step - self._teacher_plan[0]) / per_knot)
        knots = self._teacher_plan[1]
        return np.concatenate([knots[shift:], np.repeat(knots[-1:], shift, axis=0)])

    def _fly_teacher(self, info: dict[str, Any], step: int) -> np.ndarray:
        cfg, pc = self.env_config, self.config
        per_knot, knots = pc.knot_steps(cfg.agent_hz), pc.knots(cfg.agent_hz)
        s, alt_ref = _model_state(info["chase"], *info["cmd"])
        lead_pos, lead_vel, lead_energy = self.forecast.window(step - 1, knots * per_knot)
        out = np.zeros((knots, 2))
        lead_nz, lead_phi = float(info["lead"][_NZ]), float(info["lead"][_EULER][0])
        lead = np.zeros_like(info["lead"])
        for k in range(knots * per_knot):
            lead[_POS], lead[_VEL] = lead_pos[k], lead_vel[k]
            lead[_EULER] = _euler_of(lead_vel[k], lead_phi)
            lead[_NZ] = lead_nz
            action = self.guide.act(
                {
                    "lead": lead,
                    "chase": _env_state(s, alt_ref),
                    "cmd": (float(s[_S_NZC]), float(s[_S_PC])),
                }
            )
            if k % per_knot == 0:
                nz_t = float(np.clip(s[_S_NZC] + action[0] * cfg.max_delta_nz, *pc.nz_range))
                out[k // per_knot] = (nz_t, float(s[_S_PHI]))
            rng = float(np.linalg.norm(s[:3] - lead_pos[k]))
            v_t = point_mass.speed_target(
                s,
                float(np.linalg.norm(lead_vel[k])),
                float(lead_energy[k]),
                rng,
                alt_ref - s[2],
                self._dynamics,
            )
            point_mass.step(s, float(action[0]), float(action[1]), self._dynamics, v_t)
        return out

    def _rollout(
        self, chase: np.ndarray, nz_cmd: float, p_cmd: float, knots: np.ndarray, step: int
    ) -> np.ndarray:
        """Each candidate's cost over the horizon."""
        cfg, pc = self.env_config, self.config
        lead_pos, lead_vel, lead_energy = self.forecast.window(step, pc.steps(cfg.agent_hz))
        s, alt_ref = _model_state(chase, nz_cmd, p_cmd)
        weights = self._weights.copy()
        weights[point_mass.COST.index("alt_ref")] = alt_ref
        return point_mass.horizon_costs(
            s,
            np.ascontiguousarray(knots),
            pc.knot_steps(cfg.agent_hz),
            lead_pos,
            lead_vel,
            lead_energy,
            self._dynamics,
            weights,
        )


def _dynamics(cfg: TrailConfig, pc: PlannerConfig) -> np.ndarray:
    """The point-mass dynamics vector (point_mass.DYNAMICS) of these configs."""
    m = pc.model
    values = {
        "max_delta_nz": cfg.max_delta_nz,
        "nz_cmd_low": cfg.nz_cmd_range[0],
        "nz_cmd_high": cfg.nz_cmd_range[1],
        "max_delta_p": cfg.max_delta_p_rps,
        "p_cmd_max": cfg.p_cmd_max_rps,
        "roll_lag": m.roll_lag,
        "nz_wn": m.nz_wn,
        "nz_zeta": m.nz_zeta,
        "thrust": m.thrust,
        "induced": m.induced,
        "substeps": m.substeps,
        "agent_hz": cfg.agent_hz,
        "g": G_FPS2,
        "k_bank": pc.k_bank,
        "autothrottle": float(cfg.chase_autothrottle),
        "throttle_gain": m.throttle_gain,
        "throttle_accel_low": m.throttle_accel[0],
        "throttle_accel_high": m.throttle_accel[1],
        "at_k_range": cfg.autothrottle_k_range,
        "at_max_offset": cfg.autothrottle_max_offset_fps,
        "center_range": cfg.cone.center_range_ft,
    }
    return np.array([float(values[name]) for name in point_mass.DYNAMICS])


def _weights(cfg: TrailConfig, pc: PlannerConfig) -> np.ndarray:
    """The cost vector (point_mass.COST) of these configs; alt_ref is set per decision."""
    cone = _shrunk(cfg, pc.shrink)
    values = {
        "min_aspect": cone.min_aspect_deg,
        "max_aspect": cone.max_aspect_deg,
        "min_range": cone.min_range_ft,
        "max_range": cone.max_range_ft,
        "w_outside": pc.w_outside,
        "w_excursion": pc.w_excursion,
        "w_center": pc.w_center,
        "w_action": pc.w_action,
        "w_floor": pc.w_floor,
        "w_energy": pc.w_energy,
        "floor_ft": cfg.altitude_floor_ft,
        "alt_ref": 0.0,
    }
    return np.array([float(values[name]) for name in point_mass.COST])


def _shrunk(cfg: TrailConfig, share: float) -> Cone:
    """The cone with `share` of each band's half-width taken off both edges."""
    cone = cfg.cone
    da = share * 0.5 * (cone.max_aspect_deg - cone.min_aspect_deg)
    dr = share * 0.5 * (cone.max_range_ft - cone.min_range_ft)
    return replace(
        cone,
        min_aspect_deg=cone.min_aspect_deg + da,
        max_aspect_deg=cone.max_aspect_deg - da,
        min_range_ft=cone.min_range_ft + dr,
        max_range_ft=cone.max_range_ft - dr,
    )


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _euler_of(vel: np.ndarray, phi: float) -> np.ndarray:
    """Roll, pitch, yaw of a point mass flying along vel with bank phi (no angle of attack)."""
    speed = max(float(np.linalg.norm(vel)), 1e-6)
    return np.array((phi, math.asin(-vel[2] / speed), math.atan2(vel[1], vel[0])))


_S_PHI, _S_NZC, _S_PC = (point_mass.STATE.index(n) for n in ("phi", "nz_cmd", "p_cmd"))


def _model_state(chase: np.ndarray, nz_cmd: float, p_cmd: float) -> tuple[np.ndarray, float]:
    """The point-mass state (point_mass.STATE) of an env chase state and its commands, and the
    frame's origin height (altitude + pos_d)."""
    pos, vel = chase[_POS], chase[_VEL]
    speed = float(np.linalg.norm(vel))
    alt = float(chase[_ALT])
    # The env state holds no roll rate; it follows its target within ~0.2 s.
    values = (
        *pos,
        speed,
        math.asin(-vel[2] / max(speed, 1e-6)),
        math.atan2(vel[1], vel[0]),
        chase[_EULER][0],
        chase[_NZ],
        0.0,
        p_cmd,
        nz_cmd,
        p_cmd,
    )
    return np.array(values, dtype=np.float64), alt + float(pos[2])


def _env_state(s: np.ndarray, alt_ref: float) -> np.ndarray:
    """A point-mass state as an env state vector (STATE_NAMES), for the teacher."""
    n, e, d, speed, gamma, psi, phi, nz = s[:8]
    out = np.zeros(len(STATE_NAMES))
    cg = math.cos(gamma)
    out[_POS] = (n, e, d)
    out[_VEL] = speed * np.array((cg * math.cos(psi), cg * math.sin(psi), -math.sin(gamma)))
    out[_EULER] = (phi, gamma, psi)
    out[_NZ] = nz
    out[_ALT] = alt_ref - d
    out[state_index("vt_fps")[0]] = speed
    return out
