"""The world of the extended-trail task: JSBSim F-16s, frames and trail geometry, the lead, the env."""

from gymnasium.envs.registration import register, registry

from aircraft.geometry import Cone
from aircraft.lead import Segment
from aircraft.trail_env import (
    ACTION_NAMES,
    EPISODE_ENDS,
    GEODETIC_NAMES,
    OBSERVATION_NAMES,
    OBSERVATIONS,
    SAFETY_ENDS,
    SAFETY_NAMES,
    STATE_NAMES,
    TASK_ENDS,
    TIME_LIMIT,
    TrailConfig,
    TrailEnv,
)

__all__ = [
    "ACTION_NAMES",
    "ENV_ID",
    "EPISODE_ENDS",
    "GEODETIC_NAMES",
    "OBSERVATIONS",
    "OBSERVATION_NAMES",
    "SAFETY_ENDS",
    "SAFETY_NAMES",
    "STATE_NAMES",
    "TASK_ENDS",
    "TIME_LIMIT",
    "Cone",
    "Segment",
    "TrailConfig",
    "TrailEnv",
]

ENV_ID = "aircraft/ExtendedTrail-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="aircraft.trail_env:TrailEnv")
