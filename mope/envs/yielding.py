"""Gap acceptance for the scripted drivers: yield to traffic whose route crosses the ego's.

MetaDrive's IDM + PID driver only keeps distance to the car ahead in its own lane, and highway-env's
pure-pursuit driver is blind to traffic; at an unprotected left turn both drive into the oncoming
stream. :class:`GapAcceptance` adds the rule a human driver follows there. Where the ego's route
ahead and another vehicle's route ahead come within ``path_width`` of each other is a conflict
point. The ego predicts when it would reach each one if it went on (accelerating at ``go_accel``
to ``go_speed``), and when the other vehicle will (at its current speed). It brakes while the two
arrivals lie within ``time_gap`` of each other, unless it already stands in that vehicle's path
(then stopping is the danger, and it goes on).

It reads privileged simulator state (every vehicle's route and speed), like the drivers it extends.
It is a demonstrator for SAC experts (``expert.demonstrations.source=gap_acceptance``), measured
by ``python -m mope.experts.demos``; it is not a policy that is evaluated as a method or shipped.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Mapping

import numpy as np

from mope.config import ConfigError


#: The MetaDrive-only driving options added in session 41 (see :class:`GapAcceptance`).
_SESSION_41 = ("lane_change_lookahead", "curve_compensation", "roundabout_decel", "alongside_guard",
               "roundabout_path_width")

#: The MetaDrive-only options of keeping to the outer lane at roundabouts: session 43's and its session-44
#: refinement (see :class:`GapAcceptance`).
_SESSION_43 = ("roundabout_right_lane", "right_lane_from_entry")

#: Options only MetaDrive's scripted driver has; highway-env's driver refuses them.
METADRIVE_ONLY = ("pursuit", "roundabout_speed", *_SESSION_41, *_SESSION_43)

#: Options only highway-env's scripted driver has (session 44); MetaDrive's driver refuses them.
HIGHWAY_ONLY = ("rear_guard",)

#: The length (m) of a car, bumper to bumper, for the gap to a vehicle behind.
CAR_LENGTH = 5.0


@dataclass(frozen=True)
class GapAcceptance:
    """Conflict prediction on the routes ahead (lengths in m, times in s, speeds in m/s)."""

    # Two route points closer than this are one conflict point (lanes are 3.5 m apart, so
    # neighbouring and opposite lanes do not conflict).
    path_width: float = 3.0
    # Yield when the ego and another vehicle would reach a conflict point within this many seconds
    # of each other (car lengths, reaction, prediction error).
    time_gap: float = 2.0
    go_speed: float = 9.0
    go_accel: float = 2.5
    look_ahead: float = 60.0
    # Only conflict points the ego reaches within this many seconds count.
    horizon: float = 8.0
    # Vehicles farther than this from the ego are ignored.
    radius: float = 90.0
    # Braking command while yielding (MetaDrive's acceleration action: -1 full brake, 1 full throttle).
    brake: float = -1.0
    # Brake only once the nearest conflict point lies within the stopping distance at
    # ``stop_decel`` (v^2 / 2 stop_decel) plus this many metres, so that the ego drives up to the
    # crossing and stops before it instead of wherever it sees the conflict (a vehicle at rest
    # 55 m ahead held it there until the time-out on MetaDrive's roundabout). 0: off, it brakes at
    # any distance (the rule as session 17 measured it).
    stop_margin: float = 0.0
    stop_decel: float = 3.0
    # MetaDrive only: the speed limit (m/s) on a junction's turning lane and on the last ``turn_approach`` m of the
    # road before it. Above it the throttle is cut to 0, and above it + 1 m/s the driver brakes at -0.3. 0: off (the
    # IDM's own speed, about 30 km/h, on turns too). Session 28: the any-exit intersection expert, trained from these
    # demonstrations, took urban's right turns at 30-35 km/h and left the road on 7 of 8 once traffic was on
    # (experts/README.md, "Session 28").
    turn_speed: float = 0.0
    turn_approach: float = 15.0
    # MetaDrive only: steer by pure pursuit of a point this many seconds of travel ahead on the target lane (at
    # least ``pursuit_min`` m; the point follows the route into the next lane), instead of MetaDrive's IDM heading
    # + lateral PID. 0: off (the PID). Session 40: the PID leaves the road at roundabout entries and in the ring
    # (on a solid white line); see experts/README.md, "Session 40".
    pursuit: float = 0.0
    pursuit_min: float = 5.0
    # MetaDrive only: the IDM's desired speed (m/s) on a roundabout's roads (its own is 30 km/h). 0: off.
    roundabout_speed: float = 0.0
    # Session 41 (experts/README.md, "Session 41"), MetaDrive only. With ``pursuit``: the look-ahead is at least this
    # many metres per metre of lateral offset to the target lane, so that a lane change is a gentle S, not a swerve
    # (the ego crossed the curve's solid line changing lanes at its start). 0: off.
    lane_change_lookahead: float = 0.0
    # With ``pursuit``: the aim point on a curved lane moves to the curve's outside by this fraction of the corner pure
    # pursuit cuts (look-ahead^2 / 2R), so that the ego keeps to its lane's centre, not its inside edge. 0: off.
    curve_compensation: float = 0.0
    # With ``roundabout_speed``: before a roundabout the desired speed is sqrt(roundabout_speed^2 + 2 *
    # roundabout_decel * the distance to its first road), so that the ego arrives at that speed instead of braking
    # hard at the entry. 0: off.
    roundabout_decel: float = 0.0
    # On and just before a roundabout's roads, a vehicle in a neighbouring lane from this many metres behind the ego to
    # 8 m ahead of it counts as the car ahead for the IDM, so that the ego drops back instead of entering beside it.
    # 0: off.
    alongside_guard: float = 0.0
    # ``path_width`` (m) for conflicts while the ego enters a roundabout (on the road before it or its entry road);
    # traffic leaving and circling the ring passes wider of its lanes' centre lines than ``path_width``. 0: path_width.
    roundabout_path_width: float = 0.0
    # Session 43 (experts/README.md, "Session 43"), MetaDrive only. > 0: on the road before a roundabout and on its
    # roads, the IDM changes lanes only to the right (when MetaDrive's IDM deems the change safe) and never overtakes
    # to the left, so that the ego enters and circles in the outer lane. In the traces of S41's failures, traffic that
    # left the ring ran wide over the centre line into the entry's inner lane, where the ego was. 0: off.
    roundabout_right_lane: float = 0.0
    # Session 44, MetaDrive only, with ``roundabout_right_lane``: > 0: keep right only from the roundabout's entry road
    # on, not on the road before it (on urban that is the curve's last road, where session 43's cloned policies left
    # the road from the outer lane). 0: off (keep right from the road before the entry, as session 43's S43).
    right_lane_from_entry: float = 0.0
    # Session 44 (experts/README.md, "Session 44"), highway-env only. > 0: no yielding while a vehicle behind, whose
    # route runs through the ego's position, would close the gap to it within this many seconds: the ego goes on
    # instead of stopping in front of it. highway-env's IDM traffic never yields at its roundabouts and sees a car
    # standing on the next lane only ~8 m before it; in 14 of the driver's 17 urban failures (held-out seeds
    # 100000-100099) that traffic ran into the ego where it had stopped to yield, on the entry arc or in the ring.
    # 0: off.
    rear_guard: float = 0.0

    def __post_init__(self):
        for name in ("path_width", "time_gap", "go_speed", "go_accel", "look_ahead", "horizon", "radius", "stop_decel",
                     "turn_approach"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GapAcceptance.{name} must be > 0, got {getattr(self, name)}")
        if not self.stop_margin >= 0:
            raise ValueError(f"GapAcceptance.stop_margin must be >= 0 (0: off), got {self.stop_margin}")
        for name in ("turn_speed", "pursuit", "roundabout_speed", *_SESSION_41, *_SESSION_43, *HIGHWAY_ONLY):
            if not getattr(self, name) >= 0:
                raise ValueError(f"GapAcceptance.{name} must be >= 0 (0: off), got {getattr(self, name)}")
        for name, needs in (("lane_change_lookahead", "pursuit"), ("curve_compensation", "pursuit"),
                            ("roundabout_decel", "roundabout_speed"), ("right_lane_from_entry", "roundabout_right_lane")):
            if getattr(self, name) > 0 and not getattr(self, needs) > 0:
                raise ValueError(f"GapAcceptance.{name} acts only with {needs} > 0; set {needs} too (or {name}=0)")
        if not self.pursuit_min > 0:
            raise ValueError(f"GapAcceptance.pursuit_min must be > 0, got {self.pursuit_min}")

    def turn_throttle(self, throttle: float, speed: float) -> float:
        """``throttle`` limited by ``turn_speed`` at ``speed`` (m/s), for a driver on or just before a turn."""
        if self.turn_speed <= 0 or speed <= self.turn_speed:
            return float(throttle)
        return float(min(throttle, 0.0 if speed < self.turn_speed + 1.0 else -0.3))

    @classmethod
    def from_config(cls, overrides: Mapping | None, key: str = "expert.demonstrations.gap_acceptance") -> "GapAcceptance":
        """The rule with ``overrides`` (field name -> number) in place of its defaults; a bad field
        or value is a :class:`ConfigError` that names ``key``."""
        names = sorted(f.name for f in fields(cls))
        values = {}
        for name, value in dict(overrides or {}).items():
            if name not in names:
                raise ConfigError(f"config key `{key}.{name}`: GapAcceptance has no field {name!r}; "
                                  f"the fields are {names}")
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"config key `{key}.{name}`: got {value!r}; give a number")
            values[name] = float(value)
        try:
            return cls(**values)
        except ValueError as err:
            raise ConfigError(f"config key `{key}`: {err}") from None

    def ego_arrival(self, speed: float, n: int) -> np.ndarray:
        """Time (s) at which the ego reaches each of ``n`` route points 1 m apart if it goes on:
        accelerating at ``go_accel`` to ``go_speed`` (or holding a higher speed)."""
        s = np.arange(n, dtype=float)
        v0 = max(float(speed), 0.0)
        vt = max(self.go_speed, v0)
        a = self.go_accel
        s_acc = (vt ** 2 - v0 ** 2) / (2 * a)
        t_acc = (vt - v0) / a
        t_in = (np.sqrt(v0 ** 2 + 2 * a * np.minimum(s, s_acc)) - v0) / a
        return np.where(s <= s_acc, t_in, t_acc + (s - s_acc) / vt)

    def rear_threat(self, ego_speed: float, ego_pos: np.ndarray, others: list[tuple[np.ndarray, float]]) -> bool:
        """Whether a vehicle behind would close the gap to the ego within ``rear_guard`` seconds (never with
        ``rear_guard`` 0): its route ahead (``others`` as in :meth:`conflict`) passes within ``path_width`` of the
        ego's position ``j`` m on, and ``j`` less a car length, over its speed above the ego's, is under
        ``rear_guard``."""
        if self.rear_guard <= 0:
            return False
        v_ego = max(float(ego_speed), 0.0)
        for path, speed in others:
            if len(path) < 2:
                continue
            d = np.linalg.norm(path - np.asarray(ego_pos, float)[None], axis=1)
            j = int(np.argmin(d))
            closing = max(float(speed), 0.0) - v_ego
            if j >= 1 and d[j] < self.path_width and closing > 0.5 and (j - CAR_LENGTH) / closing < self.rear_guard:
                return True
        return False

    def conflict(self, ego_path: np.ndarray, ego_speed: float, ego_pos: np.ndarray,
                 others: list[tuple[np.ndarray, float]]) -> bool:
        """Whether the ego should yield now.

        Args:
            ego_path: ``(n, 2)`` points of the ego's route ahead, 1 m apart, from its position.
            ego_speed: the ego's speed.
            ego_pos: the ego's position.
            others: for each other vehicle, its route ahead as ``(m, 2)`` points 1 m apart (from its
                position) and its speed.
        """
        t_ego = self.ego_arrival(ego_speed, len(ego_path))
        near = t_ego <= self.horizon
        if not near.any():
            return False
        ego_path, t_ego = ego_path[near], t_ego[near]
        # Route points are 1 m apart, so a point's index is its distance ahead (m).
        reach = (max(float(ego_speed), 0.0) ** 2 / (2 * self.stop_decel) + self.stop_margin
                 if self.stop_margin > 0 else np.inf)
        for path, speed in others:
            if len(path) == 0:
                continue
            d = np.linalg.norm(ego_path[:, None, :] - path[None, :, :], axis=-1)
            i, j = np.nonzero(d < self.path_width)
            if len(i) == 0:
                continue
            # The ego already stands in that vehicle's path: braking would leave it there.
            if np.min(np.linalg.norm(path - ego_pos[None], axis=1)) < self.path_width:
                continue
            v = max(float(speed), 0.0)
            # A vehicle (nearly) at rest occupies its first few metres until it moves.
            t_other = np.where(j <= 4, 0.0, j / max(v, 1e-3))
            hit = (np.abs(t_ego[i] - t_other) < self.time_gap) | ((v < 0.5) & (j <= 4))
            if np.any(hit & (i <= reach)):
                return True
        return False


def lane_points(lanes, length: float, fallback) -> np.ndarray:
    """``(n, 2)`` points 1 m apart along a route given as ``[(lane, s_start), ...]`` (lanes with
    ``length`` and ``position(s, lateral)``, as both simulators' lanes have), up to ``length`` metres;
    ``[fallback]`` (a position) when the route ahead is empty."""
    pts, left = [], int(length)
    for lane, s_start in lanes:
        n = max(int(lane.length - s_start), 0)
        pts += [lane.position(s_start + k, 0.0) for k in range(min(n, left))]
        left -= n
        if left <= 0:
            break
    if not pts:
        pts = [fallback]
    return np.asarray(pts, dtype=float)[:, :2]
