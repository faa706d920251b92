"""The observation, action and info layout every backend produces (paper §II, §III).

Observation: 259 float32 values in [0, 1], MetaDrive's ``LidarStateObservation`` order.

================  =====  ==============================================================
indices           size   meaning
================  =====  ==============================================================
``[0:9]`` ego     9      0 distance to the left road edge, 1 distance to the right road edge
                         (both / total road width), 2 heading difference to the reference lane
                         (cosine to the lane's lateral direction, 0.5 = aligned), 3 speed / max
                         speed, 4 steering, 5 last steering action, 6 last throttle action
                         (actions mapped from [-1, 1] to [0, 1]), 7 yaw rate (rad per 0.1 s,
                         clipped), 8 lateral offset from the lane centre (0.5 = centred, > 0.5 =
                         right of it)
``[9:19]`` nav    10     two route checkpoints × (forward distance, sideways distance (> 0.5 =
                         to the left, as MetaDrive 0.4.3 computes it), bend radius, bend
                         direction, bend angle); distances mapped from [-50 m, 50 m] to [0, 1]
``[19:259]`` lidar 240   LiDAR distance / 50 m per beam; beam 0 points along the nose and
                         beams advance clockwise (seen from above) in 1.5° steps; 1 = nothing
================  =====  ==============================================================

Action ``[u_s, u_a]`` in [-1, 1]²: steering (positive turns left, MetaDrive's convention) and
acceleration (positive) / brake (negative).

Every step's ``info`` carries :data:`INFO_KEYS` as numpy scalars on both backends.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

OBS_DIM = 259
ACTION_DIM = 2
EGO = slice(0, 9)
NAV = slice(9, 19)
LIDAR = slice(19, 259)
LIDAR_BEAMS = 240
LIDAR_RANGE_M = 50.0
#: The ego's speed / max speed (``obs[SPEED]``; at a standstill about 1 / (max km/h + 1), under 0.02 on both backends).
SPEED = 3

#: Boolean info keys (episode outcome flags).
OUTCOME_KEYS = ("success", "crash", "out_of_road", "timeout")
#: Float info keys: route progress in [0, 1] and the three eq. 4 terms of this step's reward.
FLOAT_KEYS = ("route_completion", "reward_driving", "reward_speed", "reward_terminal")
INFO_KEYS = OUTCOME_KEYS + FLOAT_KEYS
#: String info key: the scenario kind (``intersection``, ``circular`` or ``roundabout``) of the part of
#: the route the ego is on, so a labeler can route a state to that kind's expert. A single-kind scenario
#: reports its own kind; on ``urban``, highway-env reports the seed's layout and MetaDrive the block
#: the ego drives on or towards.
SEGMENT_KEY = "segment"


def make_info(
    *,
    success: bool,
    crash: bool,
    out_of_road: bool,
    timeout: bool,
    route_completion: float,
    reward_driving: float,
    reward_speed: float,
    reward_terminal: float,
    extra: Mapping[str, object] | None = None,
) -> dict:
    """Builds the shared ``info`` dict (numpy scalars, so TorchRL's info reader can read it)."""
    info = dict(extra or {})
    info.update(
        success=np.bool_(success),
        crash=np.bool_(crash),
        out_of_road=np.bool_(out_of_road),
        timeout=np.bool_(timeout),
        route_completion=np.float32(route_completion),
        reward_driving=np.float32(reward_driving),
        reward_speed=np.float32(reward_speed),
        reward_terminal=np.float32(reward_terminal),
    )
    return info


def terminal_reward(reward, *, success: bool, crash: bool, out_of_road: bool) -> float:
    """Eq. 4's sparse term ``R_t`` for a :class:`~mope.envs.scenarios.RewardSpec`."""
    if success:
        return reward.success_reward
    if crash:
        return -reward.crash_penalty
    if out_of_road:
        return -reward.out_of_road_penalty
    return 0.0
