"""The two-ship extended-trail environment: a scripted lead F-16 and an agent-flown chase F-16."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import field
from typing import Annotated, Any, Literal, NamedTuple

import gymnasium as gym
import numpy as np
from annotated_types import Ge, Gt, Interval, Unit

from aircraft.f16 import F16, GEODETIC_NAMES, AircraftState, ControlGains, InitialCondition
from aircraft.geometry import Cone, aspect_deg, band_excursion, flight_path_rad, range_ft
from aircraft.lead import LeadAutopilot, PlanConfig, Segment, parse_plan, random_plan
from fieldrules import Span, StrictSpan, settings

__all__ = [
    "ACTION_BOUNDS",
    "ACTION_NAMES",
    "EPISODE_ENDS",
    "GEODETIC_NAMES",
    "HELD_OUT_SEED",
    "OBSERVATIONS",
    "OBSERVATION_NAMES",
    "SAFETY_ENDS",
    "SAFETY_NAMES",
    "STATE_NAMES",
    "TASK_ENDS",
    "TIME_LIMIT",
    "Observation",
    "TrailConfig",
    "TrailEnv",
    "observe",
    "state_index",
]

HELD_OUT_SEED = 10_000
"""Evaluation seeds start here; training never uses them."""
G_FPS2 = 32.174
FT_PER_RAD_LAT = 20_925_646.0  # WGS84 equatorial radius, ft: placement only, measured after

ACTION_NAMES = ("pitch", "roll")
"""The two action channels: load-factor and roll-rate target increments, in [-1, 1]."""
ACTION_BOUNDS = (-1.0, 1.0)
"""Every action channel's range (the action space is a Box of these)."""


class Observation(NamedTuple):
    """One observation: the physical quantity, its unit, and the scale it is divided by."""

    name: str
    unit: str
    scale: float
    meaning: str


OBSERVATIONS = (
    Observation("rel_pos_x", "ft", 1000.0, "lead minus chase position, chase body x (forward)"),
    Observation("rel_pos_y", "ft", 1000.0, "lead minus chase position, chase body y (right)"),
    Observation("rel_pos_z", "ft", 1000.0, "lead minus chase position, chase body z (down)"),
    Observation("rel_vel_x", "ft/s", 100.0, "lead minus chase velocity, chase body x"),
    Observation("rel_vel_y", "ft/s", 100.0, "lead minus chase velocity, chase body y"),
    Observation("rel_vel_z", "ft/s", 100.0, "lead minus chase velocity, chase body z"),
    Observation("range", "ft", 500.0, "range minus the cone's centre range"),
    Observation("aspect", "deg", 15.0, "aspect minus the cone's centre aspect"),
    Observation("range_rate", "ft/s", 100.0, "rate of change of range (> 0 opening)"),
    Observation("aspect_rate", "deg/s", 10.0, "aspect change over the last agent step"),
    Observation("sin_bank", "1", 1.0, "sine of the chase's bank angle"),
    Observation("cos_bank", "1", 1.0, "cosine of the chase's bank angle"),
    Observation("load_factor", "g", 3.0, "chase normal load factor minus 1 g"),
    Observation("roll_rate", "rad/s", 1.0, "chase body roll rate"),
    Observation("alpha", "rad", 0.2, "chase angle of attack"),
    Observation("speed", "ft/s", 100.0, "chase true airspeed minus 600 ft/s"),
    Observation("flight_path", "rad", 0.2, "chase flight-path angle (> 0 climbing)"),
    Observation("altitude", "ft", 5000.0, "chase altitude minus 15,000 ft"),
    Observation("energy_diff", "ft", 1000.0, "lead minus chase specific energy h + V^2/2g"),
    Observation("speed_diff", "ft/s", 100.0, "lead minus chase true airspeed"),
    Observation("lead_bank", "rad", 1.0, "the lead's bank angle"),
    Observation("lead_load_factor", "g", 3.0, "the lead's normal load factor minus 1 g"),
    Observation("lead_roll_rate", "rad/s", 1.0, "the lead's body roll rate"),
    Observation("cmd_load_factor", "g", 3.0, "the chase's load-factor target minus 1 g"),
    Observation("cmd_roll_rate", "rad/s", 1.0, "the chase's roll-rate target"),
)
"""The observation vector, in order: observation i is (quantity in `unit`) / `scale`."""
OBSERVATION_NAMES = tuple(o.name for o in OBSERVATIONS)
_OBS_SCALES = np.array([o.scale for o in OBSERVATIONS])
_SPEED_REF_FPS = 600.0
_ALTITUDE_REF_FT = 15_000.0

SAFETY_NAMES = ("altitude_floor", "separation", "load_factor", "alpha")
STATE_NAMES = (
    "pos_n",
    "pos_e",
    "pos_d",
    "vel_n",
    "vel_e",
    "vel_d",
    "phi",
    "theta",
    "psi",
    "alt_ft",
    "vt_fps",
    "nz",
)

TIME_LIMIT = "time_limit"
"""The end of a flight that ran its full length."""
TASK_ENDS = (TIME_LIMIT, "lost_lead", "fuel")
"""Ends that are task outcomes, not safety events (the in-cone fraction already counts the time
a flight loses by ending early)."""
SAFETY_ENDS = ("ground", "collision", "over_g", "alpha", "nonfinite", "sim_stopped")
"""Ends at a hard safety limit, or a simulation that could not go on."""
EPISODE_ENDS = TASK_ENDS + SAFETY_ENDS
"""Every value `info["termination"]` takes at the end of an episode."""


def state_index(*names: str) -> np.ndarray:
    """Positions of the named entries in a state vector (STATE_NAMES order)."""
    return np.array([STATE_NAMES.index(n) for n in names])


@settings
class TrailConfig:
    """Everything that defines the extended-trail task."""

    sim_hz: Literal[60, 120] = 120
    """JSBSim frame rate, Hz (60 or 120)."""
    agent_hz: Annotated[int, Gt(0), Unit("Hz")] = 10
    """Agent decision rate, Hz; must divide sim_hz."""
    episode_s: Annotated[float, Gt(0), Unit("s")] = 120.0
    """Episode length before truncation, s."""
    cone: Cone = field(default_factory=Cone)
    """The extended-trail cone."""
    # Initial conditions, drawn uniformly from these ranges at reset.
    lead_alt_ft: Span[Annotated[float, Gt(0), Unit("ft")]] = (12_000.0, 18_000.0)
    """Lead altitude at reset, ft."""
    lead_speed_fps: Span[Annotated[float, Gt(0), Unit("ft/s")]] = (560.0, 640.0)
    """Lead true airspeed at reset, ft/s."""
    range_ft: Span[Annotated[float, Gt(0), Unit("ft")]] = (800.0, 1200.0)
    """Initial range, ft."""
    aspect_deg: Span[Annotated[float, Interval(ge=0, le=180), Unit("deg")]] = (33.0, 42.0)
    """Initial aspect off the lead's tail, deg."""
    azimuth_deg: Span[Annotated[float, Interval(ge=-360, le=360), Unit("deg")]] = (0.0, 360.0)
    """Initial position around the tail, deg: 0 right of the lead, 90 below."""
    speed_offset_fps: Span[float] = (-20.0, 20.0)
    """Chase speed minus lead speed at reset, ft/s."""
    plan: PlanConfig = field(default_factory=PlanConfig)
    """Random lead plans."""
    # Chase controls.
    chase_throttle_margin: Annotated[float, Interval(ge=0, le=0.5)] = 0.03
    """Chase throttle (fixed) above its trim value."""
    lead_throttle_margin: Annotated[float, Interval(ge=0, le=0.5)] = 0.03
    """Lead throttle above its trim value, when it has no autothrottle. Equal margins give both
    aircraft the same excess power, so neither out-runs the other by energy alone."""
    chase_autothrottle: bool = True
    """Beyond the paper, whose chase flies a fixed throttle (False): an energy autothrottle on
    the chase that holds the speed matching the lead's specific energy at the chase's height,
    plus autothrottle_k_range per ft of range past the cone's centre. The actions are unchanged.
    On by default: with a fixed throttle not even the lookahead planner holds the cone on every
    flight (docs/results.md, the expert's ceiling)."""
    autothrottle_k_range: Annotated[float, Ge(0), Unit("(ft/s)/ft")] = 0.5
    """Chase autothrottle: speed-target increase per ft of range past the cone's centre, 1/s."""
    autothrottle_max_offset_fps: Annotated[float, Ge(0), Unit("ft/s")] = 100.0
    """Chase autothrottle: largest speed-target difference to the lead's airspeed, ft/s."""
    lead_autothrottle: bool = False
    """Whether the lead holds its initial airspeed (then the margin is only its starting point)."""
    max_delta_nz: Annotated[float, Gt(0), Unit("g per step")] = 0.4
    """Load-factor target change at action +-1, g per agent step."""
    max_delta_p_rps: Annotated[float, Gt(0), Unit("rad/s per step")] = 0.25
    """Roll-rate target change at action +-1, rad/s per agent step."""
    nz_cmd_range: StrictSpan[float] = (-1.0, 7.0)
    """Limits of the load-factor target, g."""
    p_cmd_max_rps: Annotated[float, Gt(0), Unit("rad/s")] = 1.5
    """Limit of the roll-rate target magnitude, rad/s."""
    # Safety: soft limits enter the constraint vector, hard limits end the episode.
    altitude_floor_ft: Annotated[float, Ge(0), Unit("ft")] = 5_000.0
    """Soft altitude floor, ft."""
    ground_ft: Annotated[float, Ge(0), Unit("ft")] = 200.0
    """Height above ground that counts as ground impact, ft."""
    min_separation_ft: Annotated[float, Ge(0), Unit("ft")] = 300.0
    """Soft minimum range, ft."""
    collision_ft: Annotated[float, Ge(0), Unit("ft")] = 100.0
    """Range that counts as a collision, ft."""
    lost_lead_ft: Annotated[float, Gt(0), Unit("ft")] = 6_000.0
    """Range at which the lead counts as lost, ft."""
    nz_soft: StrictSpan[float] = (-2.0, 8.0)
    """Soft load-factor limits, g."""
    nz_hard: StrictSpan[float] = (-4.0, 10.0)
    """Hard load-factor limits, g."""
    alpha_soft_deg: Annotated[float, Gt(0), Unit("deg")] = 25.0
    """Soft angle-of-attack limit, deg."""
    alpha_hard_deg: Annotated[float, Gt(0), Unit("deg")] = 40.0
    """Hard angle-of-attack limit, deg."""
    # Reward.
    w_in_cone: Annotated[float, Ge(0)] = 1.0
    """Reward per step inside the cone."""
    w_center: Annotated[float, Ge(0)] = 0.5
    """Reward per step at the cone's centre, falling off as a Gaussian."""
    w_action: Annotated[float, Ge(0)] = 0.02
    """Penalty per unit squared action."""
    w_safety: Annotated[float, Ge(0)] = 1.0
    """Penalty per unit of soft-constraint violation."""
    termination_penalty: Annotated[float, Ge(0)] = 20.0
    """Penalty on a hard-limit termination."""

    def __post_init__(self) -> None:
        if self.sim_hz % self.agent_hz:
            raise ValueError(
                f"TrailConfig.agent_hz = {self.agent_hz!r}: must divide sim_hz ({self.sim_hz})"
            )

    @property
    def substeps(self) -> int:
        """JSBSim frames per agent step."""
        return self.sim_hz // self.agent_hz

    @property
    def max_steps(self) -> int:
        """Agent steps per episode."""
        return round(self.episode_s * self.agent_hz)


LEAD_GAINS = ControlGains(k_phi=1.0, p_max_rps=0.5, nz_min=-0.5, nz_max=5.0)


def observe(
    lead: AircraftState,
    chase: AircraftState,
    rng_ft: float,
    aspect: float,
    prev_aspect: float,
    targets: tuple[float, float],
    config: TrailConfig,
) -> np.ndarray:
    """The observation (OBSERVATIONS, float32) of two aircraft states: what the env returns
    after a step, and what any other state (a counterfactual's) is observed as.

    rng_ft and aspect (deg) are the geometry's (aircraft.geometry's range_ft and aspect_deg of
    the two states), prev_aspect the aspect one agent step before, targets the chase's (load
    factor, roll rate) targets.
    """
    L, C = lead, chase
    nz_cmd, p_cmd = targets
    body_from_ned = C.body_to_frame.T
    rel_pos = body_from_ned @ (L.pos - C.pos)
    rel_vel = body_from_ned @ (L.vel - C.vel)
    rng = max(rng_ft, 1e-6)
    range_rate = float((L.pos - C.pos) @ (L.vel - C.vel)) / rng
    aspect_rate = (aspect - prev_aspect) * config.agent_hz
    e_lead = L.alt_ft + L.vt_fps**2 / (2 * G_FPS2)
    e_chase = C.alt_ft + C.vt_fps**2 / (2 * G_FPS2)
    gamma = float(flight_path_rad(C.vel, max(C.vt_fps, 1e-6)))
    cone = config.cone
    quantities = (  # in OBSERVATIONS order and units
        rel_pos[0],
        rel_pos[1],
        rel_pos[2],
        rel_vel[0],
        rel_vel[1],
        rel_vel[2],
        rng_ft - cone.center_range_ft,
        aspect - cone.center_aspect_deg,
        range_rate,
        aspect_rate,
        math.sin(C.euler[0]),
        math.cos(C.euler[0]),
        C.nz - 1.0,
        C.p_rps,
        C.alpha_rad,
        C.vt_fps - _SPEED_REF_FPS,
        gamma,
        C.alt_ft - _ALTITUDE_REF_FT,
        e_lead - e_chase,
        L.vt_fps - C.vt_fps,
        L.euler[0],
        L.nz - 1.0,
        L.p_rps,
        nz_cmd - 1.0,
        p_cmd,
    )
    return (np.array(quantities, dtype=np.float64) / _OBS_SCALES).astype(np.float32)


class TrailEnv(gym.Env):
    """Fly the chase F-16 in the lead's extended-trail cone for one episode.

    Both aircraft are JSBSim's bundled F-16, each built once and reset cheaply; the lead flies a
    plan of segments (random per reset, or `lead_plan`, or `reset(options={"lead_plan": ...})`
    for one episode) under its own autopilot, independently
    of the chase. All positions, velocities and angles are in one local north-east-down frame
    fixed at reset (ft, ft/s, rad).

    ## Action space

    `Box(-1, 1, (2,), float32)`, ACTION_NAMES:

    | index | name | effect |
    |---|---|---|
    | 0 | pitch | load-factor target += action * max_delta_nz (0.4 g), kept in nz_cmd_range (-1..7 g) |
    | 1 | roll | roll-rate target += action * max_delta_p_rps (0.25 rad/s), kept within +-1.5 rad/s |

    JSBSim-native control loops track both targets every frame. The throttle is no action: by
    default the chase autothrottle (TrailConfig.chase_autothrottle) sets it every step, holding
    the speed that matches the lead's specific energy at the chase's height plus
    autothrottle_k_range (0.5 ft/s per ft) of range past the cone's centre, within 100 ft/s of
    the lead's airspeed; with chase_autothrottle=False it is fixed, as in the paper.

    ## Observation space

    `Box(-inf, inf, (25,), float32)`: OBSERVATIONS, each a physical quantity divided by a scale
    so that it is roughly of unit size:

    | index | name | unit | scale | quantity |
    |---|---|---|---|---|
    | 0-2 | rel_pos_x, rel_pos_y, rel_pos_z | ft | 1000 | lead minus chase position, chase body axes |
    | 3-5 | rel_vel_x, rel_vel_y, rel_vel_z | ft/s | 100 | lead minus chase velocity, chase body axes |
    | 6 | range | ft | 500 | range minus the cone's centre range |
    | 7 | aspect | deg | 15 | aspect minus the cone's centre aspect |
    | 8 | range_rate | ft/s | 100 | rate of change of range (> 0 opening) |
    | 9 | aspect_rate | deg/s | 10 | aspect change over the last agent step |
    | 10, 11 | sin_bank, cos_bank | 1 | 1 | sine and cosine of the chase's bank angle |
    | 12 | load_factor | g | 3 | chase normal load factor minus 1 g |
    | 13 | roll_rate | rad/s | 1 | chase body roll rate |
    | 14 | alpha | rad | 0.2 | chase angle of attack |
    | 15 | speed | ft/s | 100 | chase true airspeed minus 600 ft/s |
    | 16 | flight_path | rad | 0.2 | chase flight-path angle (> 0 climbing) |
    | 17 | altitude | ft | 5000 | chase altitude minus 15,000 ft |
    | 18 | energy_diff | ft | 1000 | lead minus chase specific energy h + V^2/2g |
    | 19 | speed_diff | ft/s | 100 | lead minus chase true airspeed |
    | 20 | lead_bank | rad | 1 | the lead's bank angle |
    | 21 | lead_load_factor | g | 3 | the lead's normal load factor minus 1 g |
    | 22 | lead_roll_rate | rad/s | 1 | the lead's body roll rate |
    | 23 | cmd_load_factor | g | 3 | the chase's load-factor target minus 1 g |
    | 24 | cmd_roll_rate | rad/s | 1 | the chase's roll-rate target |

    The lead's bank, load factor and roll rate are what a pilot in trail sees of the lead's
    maneuver (its lift vector and where it is rolling to); the student of the lookahead planner
    needs them to act as the planner does without its forecast.

    ## Reward

    Per step: w_in_cone (1.0) inside the cone; w_center (0.5) times a Gaussian of the distance
    to the cone's centre (aspect and range, each in half band widths); minus w_action (0.02)
    times the squared action; minus the weighted sum (`safety_weights`, each w_safety = 1.0
    until `set_safety_weights` changes them) of the positive soft-limit
    values (SAFETY_NAMES: altitude floor, separation, load factor, alpha); minus
    termination_penalty (20) on an episode end at a hard limit.

    ## Episode end

    `info["termination"]` names it (EPISODE_ENDS): truncation after episode_s (`time_limit`);
    terminations `lost_lead` (range > 6,000 ft) and `fuel` (TASK_ENDS), and the SAFETY_ENDS
    `ground`, `collision` (range < 100 ft), `over_g` (load factor outside -4..10 g), `alpha`
    (> 40 deg), `nonfinite` (NaN or inf in the state: the observation is zeroed) and
    `sim_stopped` (JSBSim refused to run on). Stepping an ended episode (or before the first
    reset) raises RuntimeError: call reset().

    ## Info

    t_s, range_ft, aspect_deg, in_cone, cone_excursion, the safety vector (> 0 = violated),
    both aircraft's states (STATE_NAMES), the current targets `cmd` (nz, p), and each
    aircraft's geodetic position and attitude straight from JSBSim (`lead_geodetic`,
    `chase_geodetic`, GEODETIC_NAMES: degrees, metres above sea level), for replays.
    """

    metadata = {"render_modes": []}  # noqa: RUF012

    def __init__(
        self,
        config: TrailConfig | None = None,
        lead_plan: Iterable[Segment | Mapping] | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.config = config or TrailConfig()
        self.sim_hz = self.config.sim_hz
        self.agent_hz = self.config.agent_hz
        self.user_plan = None if lead_plan is None else parse_plan(lead_plan)
        self.observation_names = OBSERVATION_NAMES
        self.render_mode = render_mode
        self.action_space = gym.spaces.Box(*ACTION_BOUNDS, (len(ACTION_NAMES),), np.float32)
        self.observation_space = gym.spaces.Box(
            -np.inf, np.inf, (len(OBSERVATION_NAMES),), np.float32
        )
        self.lead = F16(self.config.sim_hz, LEAD_GAINS)
        self.chase = F16(self.config.sim_hz)
        self.plan: tuple[Segment, ...] = ()
        self.safety_weights = np.full(len(SAFETY_NAMES), self.config.w_safety)
        self._ended: str | None = "no episode has started"
        self.autopilot: LeadAutopilot | None = None

    def set_safety_weights(self, weights: Iterable[float]) -> None:
        """Penalty per unit of each soft-limit violation (SAFETY_NAMES order), from now on:
        a constrained trainer's Lagrange multipliers. Starts at w_safety for each."""
        w = np.asarray(list(weights), dtype=np.float64)
        if w.shape != (len(SAFETY_NAMES),) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(
                f"safety weights must be {len(SAFETY_NAMES)} finite values >= 0, got {w}"
            )
        self.safety_weights = w

    # ---------------------------------------------------------------- reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        cfg, rng = self.config, self.np_random
        u = lambda bounds: float(rng.uniform(*bounds))  # noqa: E731
        lead_ic = InitialCondition(
            lat_deg=37.0,
            lon_deg=-117.0,
            alt_ft=u(cfg.lead_alt_ft),
            psi_deg=u((0.0, 360.0)),
            vt_fps=u(cfg.lead_speed_fps),
        )
        rng_ft, asp, az = (
            u(cfg.range_ft),
            math.radians(u(cfg.aspect_deg)),
            math.radians(u(cfg.azimuth_deg)),
        )
        psi = math.radians(lead_ic.psi_deg)
        fwd = np.array((math.cos(psi), math.sin(psi), 0.0))
        right = np.array((-math.sin(psi), math.cos(psi), 0.0))
        down = np.array((0.0, 0.0, 1.0))
        offset = rng_ft * (
            -math.cos(asp) * fwd + math.sin(asp) * (math.cos(az) * right + math.sin(az) * down)
        )
        lat = math.radians(lead_ic.lat_deg)
        chase_ic = InitialCondition(
            lat_deg=lead_ic.lat_deg + math.degrees(offset[0] / FT_PER_RAD_LAT),
            lon_deg=lead_ic.lon_deg + math.degrees(offset[1] / (FT_PER_RAD_LAT * math.cos(lat))),
            alt_ft=lead_ic.alt_ft - offset[2],
            psi_deg=lead_ic.psi_deg,
            vt_fps=lead_ic.vt_fps + u(cfg.speed_offset_fps),
        )
        self.lead_ic = lead_ic  # with the plan, all a privileged teacher needs of the lead
        override = (options or {}).get("lead_plan")
        plan = self.user_plan if override is None else parse_plan(override)
        self.plan = plan or random_plan(rng, lead_ic.alt_ft, cfg.plan)
        self.autopilot = LeadAutopilot(self.plan)
        self.lead.reset(
            lead_ic, throttle_margin=cfg.lead_throttle_margin, autothrottle=cfg.lead_autothrottle
        )
        self.chase.reset(
            chase_ic, throttle_margin=cfg.chase_throttle_margin, autothrottle=cfg.chase_autothrottle
        )
        self.autopilot.reset(lead_ic.alt_ft)
        self.frame = self.lead.local_frame()
        self.steps = 0
        self._ended = None
        self.nz_cmd, self.p_cmd = 1.0, 0.0
        self.chase.set_rate_targets(self.nz_cmd, self.p_cmd)
        self._set_lead_targets()
        self._read()
        self._prev_aspect = self._aspect
        return self._observation(), self._info()

    # ----------------------------------------------------------------- step
    def step(self, action):
        if self._ended is not None:
            raise RuntimeError(f"TrailEnv.step: {self._ended}; call reset() before stepping")
        cfg = self.config
        a_nz, a_p = np.asarray(action, dtype=float).reshape(2).tolist()
        if not (math.isfinite(a_nz) and math.isfinite(a_p)):
            raise ValueError(f"action must be finite, got {action!r}")
        a_nz, a_p = _clip(a_nz, -1.0, 1.0), _clip(a_p, -1.0, 1.0)
        lo, hi = cfg.nz_cmd_range
        self.nz_cmd = _clip(self.nz_cmd + a_nz * cfg.max_delta_nz, lo, hi)
        self.p_cmd = _clip(
            self.p_cmd + a_p * cfg.max_delta_p_rps, -cfg.p_cmd_max_rps, cfg.p_cmd_max_rps
        )
        self.chase.set_rate_targets(self.nz_cmd, self.p_cmd)
        if cfg.chase_autothrottle:
            self.chase.set_speed_target(self._chase_speed_target())
        self._set_lead_targets()
        ran = self.lead.run(cfg.substeps) and self.chase.run(cfg.substeps)
        self.steps += 1
        self._prev_aspect = self._aspect
        self._read()
        termination = "sim_stopped" if not ran else self._termination()
        assert termination is None or termination in EPISODE_ENDS
        obs = self._observation()
        if termination == "nonfinite" or not math.isfinite(float(obs.sum())):
            termination = "nonfinite"
            obs = np.zeros_like(obs)
        if termination == "nonfinite":
            reward = -cfg.termination_penalty
        else:
            penalty = cfg.termination_penalty if termination else 0.0
            reward = self._reward(a_nz * a_nz + a_p * a_p) - penalty
        truncated = termination is None and self.steps >= cfg.max_steps
        info = self._info()
        if termination is not None:
            info["termination"] = termination
        elif truncated:
            info["termination"] = TIME_LIMIT
        if "termination" in info:
            self._ended = f"the episode has ended ({info['termination']})"
        return obs, float(reward), termination is not None, truncated, info

    # -------------------------------------------------------------- helpers
    def _chase_speed_target(self) -> float:
        """The chase autothrottle's speed: the lead's specific energy at the chase's height,
        faster while the range is long (TrailConfig.chase_autothrottle)."""
        cfg, L, C = self.config, self.lead_state, self.chase_state
        e_lead = L.alt_ft + L.vt_fps**2 / (2 * G_FPS2)
        v_energy = math.sqrt(max(2 * G_FPS2 * (e_lead - C.alt_ft), 0.0))
        v = v_energy + cfg.autothrottle_k_range * (self._range - cfg.cone.center_range_ft)
        return _clip(
            v,
            L.vt_fps - cfg.autothrottle_max_offset_fps,
            L.vt_fps + cfg.autothrottle_max_offset_fps,
        )

    @property
    def t_s(self) -> float:
        """Seconds since reset."""
        return self.steps / self.agent_hz

    def _set_lead_targets(self) -> None:
        assert self.autopilot is not None
        phi, gamma = self.autopilot.targets(
            self.t_s,
            self.lead.value("position/h-sl-ft"),
            self.lead.value("velocities/vt-fps"),
            1.0 / self.agent_hz,
        )
        self.lead.set_attitude_targets(phi, gamma)

    def _read(self) -> None:
        self.lead_state: AircraftState = self.lead.state(self.frame)
        self.chase_state: AircraftState = self.chase.state(self.frame)
        L, C = self.lead_state, self.chase_state
        self._range = float(range_ft(L.pos, C.pos))
        self._aspect = float(aspect_deg(L.pos, L.vel, C.pos))
        self._excursion = float(band_excursion(self._aspect, self._range, self.config.cone))
        self._safety_values = self._safety()

    def _observation(self) -> np.ndarray:
        return observe(
            self.lead_state,
            self.chase_state,
            self._range,
            self._aspect,
            self._prev_aspect,
            (self.nz_cmd, self.p_cmd),
            self.config,
        )

    def _safety(self) -> np.ndarray:
        cfg, C = self.config, self.chase_state
        alpha_deg = math.degrees(C.alpha_rad)
        return np.array(
            (
                (cfg.altitude_floor_ft - C.alt_ft) / 1000.0,
                (cfg.min_separation_ft - self._range) / cfg.min_separation_ft,
                max(C.nz - cfg.nz_soft[1], cfg.nz_soft[0] - C.nz),
                (alpha_deg - cfg.alpha_soft_deg) / 10.0,
            )
        )

    def _termination(self) -> str | None:
        cfg, L, C = self.config, self.lead_state, self.chase_state
        # A sum is finite only if every term is (NaN and inf propagate).
        total = L.pos.sum() + L.vel.sum() + C.pos.sum() + C.vel.sum() + C.nz + C.alpha_rad + L.nz
        if not math.isfinite(float(total)):
            return "nonfinite"
        if (
            min(
                C.alt_ft - self.chase.value("position/terrain-elevation-asl-ft"),
                L.alt_ft - self.lead.value("position/terrain-elevation-asl-ft"),
            )
            < cfg.ground_ft
        ):
            return "ground"
        if self._range < cfg.collision_ft:
            return "collision"
        if self._range > cfg.lost_lead_ft:
            return "lost_lead"
        if not cfg.nz_hard[0] <= C.nz <= cfg.nz_hard[1]:
            return "over_g"
        if math.degrees(C.alpha_rad) > cfg.alpha_hard_deg:
            return "alpha"
        if C.fuel_lbs <= 0.0:
            return "fuel"
        return None

    def _reward(self, action_sq: float) -> float:
        cfg, cone = self.config, self.config.cone
        da = (self._aspect - cone.center_aspect_deg) / (
            0.5 * (cone.max_aspect_deg - cone.min_aspect_deg)
        )
        dr = (self._range - cone.center_range_ft) / (0.5 * (cone.max_range_ft - cone.min_range_ft))
        in_cone = self._excursion == 0.0
        safety_cost = float(self.safety_weights @ np.maximum(self._safety_values, 0.0))
        return (
            cfg.w_in_cone * in_cone
            + cfg.w_center * math.exp(-0.5 * (da * da + dr * dr))
            - cfg.w_action * action_sq
            - safety_cost
        )

    def _info(self) -> dict[str, Any]:
        L, C = self.lead_state, self.chase_state
        return {
            "t_s": self.t_s,
            "range_ft": self._range,
            "aspect_deg": self._aspect,
            "in_cone": self._excursion == 0.0,
            "cone_excursion": self._excursion,
            "safety": self._safety_values.copy(),
            "lead": _state_vector(L),
            "chase": _state_vector(C),
            "cmd": (self.nz_cmd, self.p_cmd),
            "lead_geodetic": self.lead.geodetic(),
            "chase_geodetic": self.chase.geodetic(),
        }


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _state_vector(s: AircraftState) -> np.ndarray:
    """An aircraft's state as one vector, in STATE_NAMES order."""
    return np.concatenate((s.pos, s.vel, s.euler, (s.alt_ft, s.vt_fps, s.nz)))
