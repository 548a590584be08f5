"""One JSBSim F-16 with the project's control laws, reset cheaply and read out in a local NED frame."""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import re
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import NamedTuple

import jsbsim
import numpy as np

from aircraft.frames import LocalFrame, dcm_to_euler, euler_to_dcm, ned_from_ecef

__all__ = [
    "F16",
    "GEODETIC_NAMES",
    "AircraftState",
    "ControlGains",
    "InitialCondition",
    "TrimError",
]

_AUTOPILOT_XML = Path(__file__).with_name("models") / "ccw_autopilot.xml"
_MODEL = "f16ccw"
# JSBSim prints a banner when an FDM is built unless told otherwise before that.
os.environ.setdefault("JSBSIM_DEBUG", "0")
_FULL_TANKS_LBS = (1500.0, 1500.0)
_M_PER_FT = 0.3048
GEODETIC_NAMES = ("lon_deg", "lat_deg", "alt_m", "roll_deg", "pitch_deg", "yaw_deg")
"""What `F16.geodetic` gives, in order."""


# What `state` reads, in the order it unpacks them.
_STATE_PROPERTIES = (
    "position/ecef-x-ft",
    "position/ecef-y-ft",
    "position/ecef-z-ft",
    "velocities/ecef-x-fps",
    "velocities/ecef-y-fps",
    "velocities/ecef-z-fps",
    "position/lat-geod-rad",
    "position/long-gc-rad",
    "attitude/phi-rad",
    "attitude/theta-rad",
    "attitude/psi-rad",
    "position/h-sl-ft",
    "velocities/vt-fps",
    "accelerations/Nz",
    "velocities/p-rad_sec",
    "aero/alpha-rad",
    "propulsion/total-fuel-lbs",
)


class TrimError(RuntimeError):
    """JSBSim could not trim the F-16 at the requested initial condition."""


@dataclass(frozen=True)
class InitialCondition:
    """Where and how an F-16 starts: wings level, trimmed, in unaccelerated flight."""

    lat_deg: float = 37.0
    """Geodetic latitude."""
    lon_deg: float = -117.0
    """Longitude."""
    alt_ft: float = 15_000.0
    """Altitude above sea level."""
    psi_deg: float = 0.0
    """True heading."""
    vt_fps: float = 600.0
    """True airspeed."""
    gamma_deg: float = 0.0
    """Flight-path angle."""


@dataclass(frozen=True)
class ControlGains:
    """Gains of the native control laws in `models/ccw_autopilot.xml` (ap/<name with dashes>)."""

    k_phi: float = 1.5
    """Bank hold: roll-rate target per radian of bank error, 1/s."""
    p_max_rps: float = 1.2
    """Bank hold: largest roll-rate target, rad/s."""
    k_gamma: float = 0.35
    """Flight-path hold: flight-path rate per radian of error, 1/s."""
    nz_min: float = -2.0
    """Lowest load-factor target, g."""
    nz_max: float = 7.0
    """Highest load-factor target, g."""
    k_nz: float = 0.10
    """Load-factor loop: stick per g of error."""
    ki_nz: float = 0.8
    """Load-factor loop: stick per g-second of error."""
    ff_nz: float = 0.12
    """Load-factor loop: feed-forward stick per g above 1."""
    k_p: float = 0.25
    """Roll-rate loop: aileron per rad/s of error."""
    ki_p: float = 0.6
    """Roll-rate loop: aileron per radian of error."""
    ff_p: float = 1.0 / (0.8 * math.pi)
    """Roll-rate loop: feed-forward aileron per rad/s (steady roll rate ~0.8 cmd*pi)."""
    k_vt: float = 0.01
    """Autothrottle: throttle per ft/s of speed error."""
    ki_vt: float = 0.002
    """Autothrottle: throttle per ft of speed error integrated."""
    throttle_min: float = 0.05
    """Lowest throttle the autothrottle may set."""
    throttle_max: float = 0.5
    """Highest throttle (0.5 is full military power; above it is afterburner)."""

    def properties(self) -> dict[str, float]:
        """JSBSim property name -> value."""
        return {
            "ap/" + f.name.replace("_", "-"): float(getattr(self, f.name)) for f in fields(self)
        }


class AircraftState(NamedTuple):
    """One aircraft's state; vectors are in the episode's local NED frame (ft, ft/s, rad)."""

    pos: np.ndarray
    """Position (north, east, down), ft."""
    vel: np.ndarray
    """Velocity relative to the earth (north, east, down), ft/s."""
    euler: np.ndarray
    """Roll, pitch, yaw of the body axes relative to the local frame, rad."""
    alt_ft: float
    """Altitude above sea level, ft."""
    vt_fps: float
    """True airspeed, ft/s."""
    nz: float
    """Normal load factor, g (+1 in level flight)."""
    p_rps: float
    """Body roll rate, rad/s."""
    alpha_rad: float
    """Angle of attack, rad."""
    fuel_lbs: float
    """Fuel on board, lb."""
    body_to_frame: np.ndarray
    """3x3 rotation whose columns are the body axes in the frame (the DCM of `euler`)."""


def _model_root() -> Path:
    """A JSBSim root holding the bundled F-16 with the project's autopilot as a <system>.

    Derived at run time from the wheel's own f16.xml (nothing is copied into the project), in a
    folder named by the hash of both inputs, written atomically so parallel workers agree.
    """
    bundled = Path(jsbsim.get_default_root_dir())
    f16_xml = (bundled / "aircraft" / "f16" / "f16.xml").read_text()
    autopilot = _AUTOPILOT_XML.read_text()
    digest = hashlib.sha256((f16_xml + autopilot + jsbsim.__version__).encode()).hexdigest()[:16]
    root = Path(tempfile.gettempdir()) / f"ccw-trail-jsbsim-{digest}"
    model_dir = root / "aircraft" / _MODEL
    if (model_dir / f"{_MODEL}.xml").exists():
        return root
    derived, count = re.subn(
        r"(\s*<flight_control\b)", '\n <system file="ccw_autopilot"/>\n\\1', f16_xml, count=1
    )
    if count != 1:
        raise RuntimeError(f"no <flight_control> in {bundled}/aircraft/f16/f16.xml")
    staging = Path(tempfile.mkdtemp(prefix="ccw-trail-staging-"))
    (staging / "aircraft" / _MODEL / "Systems").mkdir(parents=True)
    (staging / "aircraft" / _MODEL / f"{_MODEL}.xml").write_text(derived)
    (staging / "aircraft" / _MODEL / "Systems" / "ccw_autopilot.xml").write_text(autopilot)
    for system in (bundled / "aircraft" / "f16" / "Systems").glob("*.xml"):
        os.symlink(system, staging / "aircraft" / _MODEL / "Systems" / system.name)
    os.symlink(bundled / "engine", staging / "engine")
    os.symlink(bundled / "systems", staging / "systems")
    with contextlib.suppress(OSError):  # another process won the race; its copy is identical
        os.rename(staging, root)
    return root


class F16:
    """One JSBSim FGFDMExec flying the bundled F-16 under the project's native control laws.

    The FDM is built once; `reset` reuses it (creating one costs many resets). Targets are set with
    `set_rate_targets` (chase) or `set_attitude_targets` (lead); `run` advances the simulation.
    """

    def __init__(self, sim_hz: int = 120, gains: ControlGains | None = None) -> None:
        self.sim_hz = sim_hz
        self.gains = gains or ControlGains()
        self.fdm = jsbsim.FGFDMExec(str(_model_root()))
        self.fdm.set_debug_level(0)
        if not self.fdm.load_model(_MODEL):
            raise RuntimeError(f"JSBSim could not load the {_MODEL} model")
        self.fdm.set_dt(1.0 / sim_hz)
        pm = self.fdm.get_property_manager()
        self._node = {}
        for name in (
            *_STATE_PROPERTIES,
            "position/terrain-elevation-asl-ft",
            "ap/mode",
            "ap/nz-target-set",
            "ap/p-target-set-rps",
            "ap/phi-target-rad",
            "ap/gamma-target-rad",
            "ap/vt-target-fps",
            "ap/autothrottle",
            "ap/throttle-base",
            "ap/engaged",
            "fcs/throttle-cmd-norm",
        ):
            node = pm.get_node(name, False)
            if node is None:
                raise RuntimeError(f"JSBSim property {name} is missing from the {_MODEL} model")
            self._node[name] = node
        self._get = {k: n.get_double_value for k, n in self._node.items()}
        self._state_getters = tuple(self._get[name] for name in _STATE_PROPERTIES)
        self._set = {k: n.set_double_value for k, n in self._node.items()}
        # Every reset then takes the same path: reset_to_initial_conditions, never a first run_ic.
        self.fdm.run_ic()
        self.trim_throttle = float("nan")

    def reset(
        self, ic: InitialCondition, throttle_margin: float = 0.0, autothrottle: bool = False
    ) -> None:
        """Place the aircraft at `ic`, refuel, start the engine, trim, and hand over to the laws.

        Throttle afterwards is the trim throttle plus `throttle_margin`, held fixed unless
        `autothrottle`, which then holds the initial airspeed.
        """
        fdm = self.fdm
        # JSBSim converts each IC setting through the others already held (and its trim writes
        # its solution back into them), so the last episode leaks into this one's rounding:
        # two passes through a fixed IC land on exactly the same IC whatever came before.
        for step in (InitialCondition(), InitialCondition(), ic):
            self._set_ic(step)
        fdm.reset_to_initial_conditions(0)

        # After the reset: JSBSim's reset restores every <property value=...> to its XML default.
        for name, value in self.gains.properties().items():
            fdm[name] = value
        # Fuel is refilled on every reset: a 2-minute flight at military power burns ~350 lb of 3,000.
        for i, lbs in enumerate(_FULL_TANKS_LBS):
            fdm[f"propulsion/tank[{i}]/contents-lbs"] = lbs
        fdm["propulsion/set-running"] = -1
        self._set["ap/engaged"](0)
        self._set["ap/mode"](0)
        self._set["ap/autothrottle"](0)
        self._set["ap/nz-target-set"](1.0)
        self._set["ap/p-target-set-rps"](0.0)
        fdm["fcs/elevator-cmd-norm"] = 0.0
        fdm["fcs/aileron-cmd-norm"] = 0.0
        fdm["fcs/rudder-cmd-norm"] = 0.0
        # The trim starts from the controls it finds: start it from the same ones every time.
        for control in (
            "fcs/pitch-trim-cmd-norm",
            "fcs/roll-trim-cmd-norm",
            "fcs/yaw-trim-cmd-norm",
        ):
            fdm[control] = 0.0
        fdm["fcs/throttle-cmd-norm"] = 0.5
        try:
            fdm["simulation/do_simple_trim"] = 1
        except jsbsim.TrimFailureError as exc:
            raise TrimError(
                f"F-16 trim failed at {ic.alt_ft:.0f} ft, {ic.vt_fps:.0f} ft/s, "
                f"gamma {ic.gamma_deg:.1f} deg: {exc}"
            ) from None
        self.trim_throttle = float(fdm["fcs/throttle-cmd-norm"])
        throttle = min(self.gains.throttle_max, self.trim_throttle + throttle_margin)
        self._set["ap/throttle-base"](throttle)
        self._set["fcs/throttle-cmd-norm"](throttle)
        self._set["ap/vt-target-fps"](ic.vt_fps)
        self._set["ap/autothrottle"](1.0 if autothrottle else 0.0)
        self._set["ap/engaged"](1)
        self._zero_integrators()

    def _zero_integrators(self) -> None:
        """Zero the laws' integrators in one frame of suspended integration (dt = 0)."""
        fdm = self.fdm
        fdm["ap/reset-integrators"] = 1
        fdm["ap/mode"] = 1
        fdm["ap/autothrottle"], autothrottle = 1, fdm["ap/autothrottle"]
        fdm.suspend_integration()
        fdm.run()
        fdm.resume_integration()
        fdm["ap/reset-integrators"] = 0
        fdm["ap/mode"] = 0
        fdm["ap/autothrottle"] = autothrottle

    def _set_ic(self, ic: InitialCondition) -> None:
        fdm = self.fdm
        # Clear what the last trim left (alpha, beta, rates) and the spurious ~1e-13 ft/s "wind"
        # the IC's velocity conversions accumulate.
        for name in (
            "ic/alpha-deg",
            "ic/beta-deg",
            "ic/p-rad_sec",
            "ic/q-rad_sec",
            "ic/r-rad_sec",
            "ic/terrain-elevation-ft",
            "ic/vw-mag-fps",
        ):
            fdm[name] = 0.0
        fdm["ic/lat-geod-deg"] = ic.lat_deg
        fdm["ic/long-gc-deg"] = ic.lon_deg
        fdm["ic/h-sl-ft"] = ic.alt_ft
        fdm["ic/psi-true-deg"] = ic.psi_deg
        fdm["ic/vt-fps"] = ic.vt_fps
        fdm["ic/gamma-deg"] = ic.gamma_deg
        fdm["ic/phi-deg"] = 0.0

    def set_rate_targets(self, nz: float, p_rps: float) -> None:
        """Rate mode: track load factor `nz` (g) and body roll rate `p_rps` (rad/s)."""
        self._set["ap/mode"](0)
        self._set["ap/nz-target-set"](nz)
        self._set["ap/p-target-set-rps"](p_rps)

    def set_speed_target(self, vt_fps: float) -> None:
        """The airspeed the autothrottle holds (when reset with autothrottle=True), ft/s."""
        self._set["ap/vt-target-fps"](vt_fps)

    def set_attitude_targets(self, phi_rad: float, gamma_rad: float) -> None:
        """Attitude mode: hold bank `phi_rad` and flight-path angle `gamma_rad`."""
        self._set["ap/mode"](1)
        self._set["ap/phi-target-rad"](phi_rad)
        self._set["ap/gamma-target-rad"](gamma_rad)

    def run(self, substeps: int) -> bool:
        """Advance `substeps` simulation frames; False if JSBSim stopped."""
        run = self.fdm.run
        for _ in range(substeps):  # noqa: SIM110 - a generator costs ~0.3 us a frame here
            if not run():
                return False
        return True

    def value(self, name: str) -> float:
        """A cached property's value."""
        return self._get[name]()

    def ecef(self) -> tuple[np.ndarray, np.ndarray]:
        """Position (ft) and earth-relative velocity (ft/s) in ECEF."""
        g = self.value
        pos = np.array((g("position/ecef-x-ft"), g("position/ecef-y-ft"), g("position/ecef-z-ft")))
        vel = np.array(
            (g("velocities/ecef-x-fps"), g("velocities/ecef-y-fps"), g("velocities/ecef-z-fps"))
        )
        return pos, vel

    def local_frame(self) -> LocalFrame:
        """A NED frame with its origin here and now."""
        g = self.value
        pos, _ = self.ecef()
        return LocalFrame(pos, ned_from_ecef(g("position/lat-geod-rad"), g("position/long-gc-rad")))

    def geodetic(self) -> np.ndarray:
        """JSBSim's own geodetic position and attitude, as a replay wants them (GEODETIC_NAMES):
        longitude and latitude in degrees, altitude above sea level in metres, roll, pitch and
        yaw (true heading, 0-360) of the body relative to the local horizon, degrees."""
        g = self.value
        return np.array(
            (
                math.degrees(g("position/long-gc-rad")),
                math.degrees(g("position/lat-geod-rad")),
                g("position/h-sl-ft") * _M_PER_FT,
                math.degrees(g("attitude/phi-rad")),
                math.degrees(g("attitude/theta-rad")),
                math.degrees(g("attitude/psi-rad")) % 360.0,
            )
        )

    def state(self, frame: LocalFrame) -> AircraftState:
        """The state with vectors and Euler angles expressed in `frame`."""
        (x, y, z, vx, vy, vz, lat, lon, phi, theta, psi, alt, vt, nz, p, alpha, fuel) = [
            get() for get in self._state_getters
        ]
        # Body -> this aircraft's own NED -> ECEF -> the episode frame, so that positions,
        # velocities and attitude all share one frame however far the aircraft has flown.
        rot = frame.rotation
        body_to_frame = rot @ ned_from_ecef(lat, lon).T @ euler_to_dcm(phi, theta, psi)
        return AircraftState(
            rot @ (np.array((x, y, z)) - frame.origin),
            rot @ np.array((vx, vy, vz)),
            dcm_to_euler(body_to_frame),
            alt,
            vt,
            nz,
            p,
            alpha,
            fuel,
            body_to_frame,
        )
