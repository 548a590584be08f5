"""The world of the extended-trail task: JSBSim F-16s, frames and trail geometry, the lead, the env."""

from gymnasium.envs.registration import register, registry

from aircraft.geometry import Cone
from aircraft.lead import Segment
from aircraft.trail_env import OBSERVATION_NAMES, SAFETY_NAMES, STATE_NAMES, TrailConfig, TrailEnv

__all__ = [
    "ENV_ID",
    "OBSERVATION_NAMES",
    "SAFETY_NAMES",
    "STATE_NAMES",
    "Cone",
    "Segment",
    "TrailConfig",
    "TrailEnv",
]

ENV_ID = "aircraft/ExtendedTrail-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="aircraft.trail_env:TrailEnv")
