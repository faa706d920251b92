"""highway-env backend: the mope scenarios on highway-env 1.12 with MetaDrive's observation layout.

The road layouts are mope's own (:mod:`mope.envs.highway_layouts`), built from highway-env
``StraightLane`` / ``CircularLane`` objects on a plain ``Road`` (not ``RegulatedRoad``, whose
``enforce_road_rules`` deep-copies vehicles and dominates highway-env's intersection): ego =
highway-env's kinematic ``Vehicle`` driven through ``ContinuousAction``; traffic = ``IDMVehicle``
(IDM + MOBIL) with planned routes. The observation, reward, outcome flags and seeding follow
:class:`mope.envs.metadrive_backend.MetaDriveDrivingEnv` (see :mod:`mope.envs.layout`).

Coordinate conventions
    highway-env's world frame has x to the right and **y down** on its screen, and the screen is a
    view from above with right-hand traffic. So headings grow *clockwise seen from above*, a lane's
    positive lateral coordinate is to the driver's right, ``CircularLane(clockwise=True)`` turns
    right, and highway-env's positive steering turns **right**. mope's action is MetaDrive's
    (``action[0] > 0`` turns left, ``action[1] > 0`` accelerates, < 0 brakes), so the backend sends
    highway-env ``[action[1], -action[0]]`` (its ContinuousAction order is [acceleration, steering]).
    LiDAR beam ``i`` points at heading ``+ i · 1.5°`` in highway-env's frame, which is clockwise from
    the nose seen from above: beam 60 looks right, beam 180 left.

Observation (259 float32 in [0, 1]; MetaDrive's ``state_obs.py`` / ``_get_info_for_checkpoint``):
    * ``[0:2]`` distance to the left / right edge of the current route road (lane 0's left border /
      the last lane's right border) divided by MetaDrive's ``(MAX_LANE_NUM + 1) · MAX_LANE_WIDTH``
      = 18 m. ``[2]`` ``sin(heading − lane heading) / 2 + 0.5`` (MetaDrive's cosine to the lane's
      rightward normal). ``[3]`` ``(v_kmh + 1) / (v_max_kmh + 1)``. ``[4]`` current steering and
      ``[5]`` last steering action, ``[6]`` last throttle action, all ``(a + 1) / 2`` in mope's sign
      convention (highway-env's kinematic model applies the commanded steering at once, so [4] and
      [5] coincide, as they do in MetaDrive's own observation). ``[7]`` unsigned yaw rate
      ``|Δheading| / Δt`` (Δt = one env step, 0.1 s at 10 Hz, as MetaDrive), clipped to 1.
      ``[8]`` ``(lateral · 2 / 4.5 + 1) / 2`` on the route lane the ego is on.
    * ``[9:19]`` two checkpoints: the end of the current route road and of the next one (the same
      one on the last road), at the road's lateral middle; forward / leftward offset in the ego
      frame clipped to 50 m and mapped to [0, 1]; then bend radius / (60 m + lanes · width),
      clockwise flag (1 = right bend, 0 = left bend, 0.5 straight), arc angle / 135° mapped
      ``(x + 1) / 2``. Differences to MetaDrive: the "roads" are highway-env's (from, to) node pairs
      of the layout, not MetaDrive block sockets, so checkpoints sit at different places; MetaDrive
      switches to the next checkpoint 5 m into a road, here as soon as the ego is on it.
    * ``[19:259]`` 240 beams, 50 m, from the ego's centre, hitting other vehicles' boxes and the road
      edges: the outline of the union of all lanes (a lane border or lane end is an edge where the
      ground just beyond it is on no lane), precomputed as segments at every reset and ray-cast with
      numpy. Islands between entries and exits and the curbs of the junction corners are edges; the
      line between two opposite-direction lanes is not (MetaDrive's yellow line is invisible to its
      LiDAR too).

Reward (eq. 4): ``c1 · Δd + c2 · v / v_max + R_t``; Δd is the change of the longitudinal coordinate
    on the route lane the ego is on (both positions measured on that lane, as MetaDrive does), so it
    equals d_t − d_{t−1} of d = lengths of completed route roads + coordinate on the current one, and
    a lane change inside a curve does not make d jump. ``v`` is the ego speed (never negative: brake
    stops the car, no reverse, as in MetaDrive).

Outcomes
    * success: the ego is on the last road of its route and within ``arrive_margin`` of its end
      (checked here; highway-env's ``has_arrived`` is not used).
    * crash: ``vehicle.crashed`` (highway-env's box-overlap check against every vehicle).
    * out_of_road: a corner of the ego's box is off the paved area (MetaDrive ends an episode when
      the body touches a road-edge line; here leaving the edge by any corner). Driving onto the
      opposite lane is not out of road (MetaDrive counts crossing its yellow line).
    * timeout (truncation) after ``spec.horizon`` steps.
    Leaving the route (e.g. going straight at the left-turn junction) does not end the episode
    itself; the exits are short, so such an episode ends out of road at the end of a wrong exit.

Traffic: every layout lists spawn slots every ``slot_length`` m along its traffic lanes; at reset
    each slot holds an IDM vehicle with probability ``traffic_density`` (as MetaDrive fills its spawn
    points), at most ``max_vehicles``. Vehicles that reach the end of their route re-enter at a free
    spawn lane start, and vehicles crashed for 2 s are removed and re-enter the same way, so the
    flow stays steady over 1000-step episodes. IDM vehicles follow each other on their lanes but
    there is no right-of-way logic: they do not yield to the ego at merges or junctions (the ego must
    find the gap). In the intersection only the oncoming approach carries traffic so that IDM paths
    never cross each other. The roundabout's ``npc_yield: true`` (off by default) makes the road a
    highway-env ``RegulatedRoad`` whose ring lanes have priority: an IDM vehicle entering the ring
    then stops where it predicts a conflict with ring traffic (the ego included) within 3 s.

Urban: each scenario seed draws one of ``layouts`` (intersection / circular / roundabout) with that
    layout's options (defaults merged with ``highway.<layout>``) and the urban scenario's denser
    ``traffic_density``. The action ranges (``max_acceleration``, ``max_steering_deg``) and render
    settings are fixed when the highway-env env is built, from the first layout's options.

Speed: highway-env's ``get_closest_lane_index`` (a Python loop over every lane, per vehicle and
    simulation step) is replaced, on mope's own road networks only, by a vectorised version that
    returns the same lane; what remains is mostly IDM / MOBIL behaviour (``IDMVehicle.act``) and
    highway-env's pairwise collision checks, then the LiDAR ray cast.

Seeding: ``reset(seed=s)`` seeds ``self.np_random``, which draws the scenario seed from the split's
    range; the scenario seed then seeds highway-env's ``np_random`` (layout sampling, traffic, IDM
    parameters), so the same scenario seed and actions give the same observations.
"""

from __future__ import annotations

import functools
import math
import os
from typing import Any

import gymnasium as gym
import numpy as np

from mope.config import ConfigError
from mope.envs.layout import ACTION_DIM, LIDAR_BEAMS, LIDAR_RANGE_M, OBS_DIM, SEGMENT_KEY, make_info, terminal_reward
from mope.envs.scenarios import ScenarioSpec, choose_scenario_seed
from mope.envs.yielding import METADRIVE_ONLY, GapAcceptance, lane_points

_ENV_KEYS = {"simulation_frequency", "policy_frequency"}
#: MetaDrive's lateral normaliser: (MAX_LANE_NUM + 1) * MAX_LANE_WIDTH.
_TOTAL_WIDTH = 18.0
_MAX_LANE_WIDTH = 4.5
_NAVI_DIST = 50.0
_CURVE_RADIUS_MAX = 60.0
_CURVE_ANGLE_MAX = 135.0
_CRASH_CLEAR_S = 2.0
_BEAM_ANGLES = np.arange(LIDAR_BEAMS) * (2 * np.pi / LIDAR_BEAMS)


def _clip01(x):
    return min(max(float(x), 0.0), 1.0)


def _core_class():
    """The AbstractEnv subclass that holds the highway-env scene (defined lazily: keeps imports light)."""
    from highway_env.envs.common.abstract import AbstractEnv
    from highway_env.envs.common.observation import ObservationType

    class _NullObservation(ObservationType):
        def space(self):
            return gym.spaces.Box(0.0, 1.0, (0,), np.float32)

        def observe(self):
            return np.zeros(0, np.float32)

    class MopeHighwayCore(AbstractEnv):
        """highway-env env whose scene comes from a mope layout; obs / reward / ends live in the wrapper."""

        def __init__(self, builder, config=None):
            self._builder = builder
            super().__init__(config=config, render_mode="rgb_array")

        def define_spaces(self) -> None:
            super().define_spaces()
            self.observation_type = _NullObservation(self)
            self.observation_space = self.observation_type.space()

        def _reset(self) -> None:
            self._builder(self)

        def _reward(self, action) -> float:
            return 0.0

        def _rewards(self, action) -> dict:
            return {}

        def _is_terminated(self) -> bool:
            return False

        def _is_truncated(self) -> bool:
            return False

        def _info(self, obs, action=None) -> dict:
            return {}

    return MopeHighwayCore


class HighwayDrivingEnv(gym.Env):
    """A mope scenario on highway-env, as a gymnasium env with MetaDriveDrivingEnv's contract.

    Args:
        spec: the scenario.
        split: ``train`` or ``eval``: which seed range episodes come from.
        env_cfg: backend options (``conf/env/highway.yaml``): ``simulation_frequency``,
            ``policy_frequency`` (Hz; 10 / 10 gives MetaDrive's 0.1 s step).
        render_mode: ``None`` or ``rgb_array``; :meth:`render` returns a frame either way.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, spec: ScenarioSpec, split: str = "train", env_cfg: dict[str, Any] | None = None,
                 render_mode: str | None = None):
        from mope.envs.highway_layouts import validate_options

        env_cfg = dict(env_cfg or {})
        unknown = sorted(set(env_cfg) - _ENV_KEYS)
        if unknown:
            raise ConfigError(f"config key `env.{unknown[0]}`: unknown highway backend option(s) {unknown}; "
                              f"known options are {sorted(_ENV_KEYS)}")
        sim_f = env_cfg.get("simulation_frequency", 10)
        pol_f = env_cfg.get("policy_frequency", 10)
        for key, val in (("simulation_frequency", sim_f), ("policy_frequency", pol_f)):
            if not (isinstance(val, int) and not isinstance(val, bool) and val > 0):
                raise ConfigError(f"config key `env.{key}`: got {val!r}; it must be a positive integer (Hz)")
        if sim_f % pol_f:
            raise ConfigError(f"config key `env.simulation_frequency`: {sim_f} Hz is not a multiple of "
                              f"policy_frequency {pol_f} Hz")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not supported; use None or 'rgb_array'")
        self.spec_ = spec
        self.split = split
        self.seed_range = spec.seeds(split)
        self.render_mode = render_mode
        self.options = validate_options(spec.name, spec.kind, spec.highway)
        self.dt = 1.0 / pol_f
        self._sim_f, self._pol_f = int(sim_f), int(pol_f)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (OBS_DIM,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.scenario_seed: int | None = None
        self.layout = None
        self.layout_options: dict | None = None
        self._core = None

    # ------------------------------------------------------------------ properties for tools/tests
    @property
    def core(self):
        """The wrapped highway-env env (``core.road``, ``core.vehicle``): for tests and scripted drivers."""
        return self._core

    @property
    def ego(self):
        return self._core.vehicle

    @property
    def route(self) -> list:
        """The ego's planned roads ``[(from, to), ...]``; the destination is the end of the last."""
        return list(self.layout.route)

    @property
    def route_index(self) -> int:
        """Index in :attr:`route` of the road the ego is on."""
        return self._k

    # ------------------------------------------------------------------ scene construction
    def _layout_options(self, rng) -> tuple[str, dict]:
        if self.spec_.kind != "urban":
            return self.spec_.kind, self.options
        layouts = self.options["layouts"]
        kind = layouts[int(rng.integers(len(layouts)))]
        return kind, self.options[kind]

    def _build(self, core) -> None:
        from highway_env.road.road import Road

        from mope.envs.highway_layouts import BUILDERS

        rng = core.np_random  # seeded by the episode's scenario seed
        # spec.map_seed: every episode is built on the layout of that seed; the episode's seed draws the traffic.
        layout_rng = rng if self.spec_.map_seed is None else np.random.default_rng(int(self.spec_.map_seed))
        kind, opts = self._layout_options(layout_rng)
        layout = BUILDERS[kind](opts, layout_rng)
        self.layout, self.layout_options = layout, opts
        self._geometry()
        if opts.get("npc_yield"):
            # RegulatedRoad predicts every vehicle along its route, through highway-env's
            # position_heading_along_route, which keeps the current lane id into a road with fewer lanes
            # (ring lane 1 into a one-lane exit: IndexError); this instance's copy falls back to lane 0 there.
            layout.net.position_heading_along_route = _route_position_fn(layout.net)
            core.road = _yielding_road_class()(network=layout.net, np_random=rng, record_history=False)
        else:
            core.road = Road(network=layout.net, np_random=rng, record_history=False)
        lane = layout.net.get_lane(layout.ego_lane)
        ego = core.action_type.vehicle_class(core.road, lane.position(layout.ego_long, 0.0),
                                             lane.heading_at(layout.ego_long), layout.ego_speed)
        ego.MIN_SPEED, ego.MAX_SPEED = 0.0, float(opts["v_max"])
        core.road.vehicles.append(ego)
        core.vehicle = ego
        # traffic: every slot is filled with probability traffic_density
        density = self.spec_.traffic_density
        n_slots = len(layout.slots)
        fill = rng.random(n_slots) < density if n_slots else np.zeros(0, bool)
        idx = np.flatnonzero(fill)
        if len(idx) > int(opts["max_vehicles"]):
            idx = np.sort(rng.choice(idx, int(opts["max_vehicles"]), replace=False))
        for i in idx:
            lane_index, s = layout.slots[int(i)]
            core.road.vehicles.append(self._make_npc(core.road, lane_index, s, rng))
        self._crash_time: dict[int, float] = {}

    def _make_npc(self, road, lane_index, s, rng):
        from highway_env.vehicle.behavior import IDMVehicle

        opts = self.layout_options
        speed = float(rng.uniform(*opts["npc_speed"])) if opts["npc_speed"][1] > opts["npc_speed"][0] \
            else float(opts["npc_speed"][0])
        v = IDMVehicle.make_on_lane(road, lane_index, longitudinal=float(s), speed=speed)
        v.target_speed = v.mope_target_speed = speed
        v.plan_route_to(self.layout.destination(lane_index, rng))
        v.randomize_behavior()
        return v

    def _geometry(self) -> None:
        from mope.envs.highway_geometry import LaneSet, road_edges

        net = self.layout.net
        lanes = []
        self._lane_ids = []
        for _from, tos in net.graph.items():
            for _to, ls in tos.items():
                for i, lane in enumerate(ls):
                    lanes.append(lane)
                    self._lane_ids.append((_from, _to, i))
        self.lane_set = LaneSet(lanes)
        # highway-env loops over every lane in Python for every vehicle and simulation step; this
        # instance-level replacement computes the same distances at once (the network is ours alone).
        net.get_closest_lane_index = self.lane_set.closest_lane_fn(self._lane_ids)
        self.edges = road_edges(self.lane_set)
        self._route_lanes = [net.graph[a][b] for a, b in self.layout.route]
        self._route_sets = [LaneSet(ls) for ls in self._route_lanes]
        ref = [ls[0].length for ls in self._route_lanes]
        self._cum = np.concatenate([[0.0], np.cumsum(ref)])
        self._total = float(self._cum[-1])

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.scenario_seed = scenario_seed = choose_scenario_seed(self.spec_, self.split, self.np_random, options)
        if self._core is None:
            self._core = self._make_core()
        self._core.reset(seed=scenario_seed)
        self._steps = 0
        self._k = 0
        self._last_action = np.zeros(2)
        ego = self.ego
        self._prev_pos = ego.position.copy()
        self._prev_heading = float(ego.heading)
        self._route_path = None
        obs = self.observe()
        return obs, self._make_info(False, False, False, False, 0.0, 0.0, 0.0)

    def route_polyline(self, step: float = 1.0) -> np.ndarray:
        """Centre line of the ego's route (one lane per road), sampled every ``step`` metres."""
        net = self.layout.net
        lane = net.get_lane(self.layout.ego_lane)
        pts = [lane.position(s, 0.0) for s in np.arange(0.0, lane.length, step)]
        end = lane.position(lane.length, 0.0)
        for a, b in self.route[1:]:
            lane = min(net.graph[a][b], key=lambda l: np.linalg.norm(l.position(0.0, 0.0) - end))
            pts += [lane.position(s, 0.0) for s in np.arange(0.0, lane.length, step)]
            end = lane.position(lane.length, 0.0)
        pts.append(end)
        return np.array(pts)

    def scripted_action(self, target_speed: float = 7.0, lookahead: float = 6.0,
                        gap_acceptance: GapAcceptance | None = None) -> np.ndarray:
        """Pure pursuit along the route with privileged state, in mope's action convention.

        By itself blind to traffic (it crashes in some episodes with traffic); with
        ``gap_acceptance`` it brakes while another vehicle's route would cross its own within that
        rule's time gap (:mod:`mope.envs.yielding`). Used by the demo, tests and as a demonstrator.
        """
        if gap_acceptance is not None and gap_acceptance.turn_speed > 0:
            raise ConfigError("config key `expert.demonstrations.gap_acceptance.turn_speed`: the turn speed limit is "
                              "MetaDrive's (its IDM driver takes turns at lane speed); highway-env's driver already "
                              f"drives at {target_speed} m/s. Leave it at 0 here")
        for name in METADRIVE_ONLY:
            if gap_acceptance is not None and getattr(gap_acceptance, name) > 0:
                raise ConfigError(f"config key `expert.demonstrations.gap_acceptance.{name}`: MetaDrive's driver only "
                                  f"(highway-env's already steers by pure pursuit at {target_speed} m/s). Leave it at 0 here")
        if self._route_path is None:
            self._route_path = self.route_polyline()
        path, ego = self._route_path, self.ego
        i = int(np.argmin(np.linalg.norm(path - ego.position, axis=1)))
        d = path[min(i + int(lookahead), len(path) - 1)] - ego.position
        alpha = (math.atan2(d[1], d[0]) - ego.heading + math.pi) % (2 * math.pi) - math.pi
        # alpha > 0: the target is clockwise (to the right in highway-env's y-down frame): steer right
        steer = -float(np.clip(2.0 * alpha, -1.0, 1.0))
        throttle = float(np.clip(0.5 * (target_speed - ego.speed), -1.0, 1.0))
        if gap_acceptance is not None and self.must_yield(gap_acceptance, path[i:]):
            throttle = gap_acceptance.brake
        return np.array([steer, throttle], dtype=np.float32)

    def must_yield(self, rule: GapAcceptance, ego_path: np.ndarray) -> bool:
        """Whether ``rule`` tells the ego (route ahead ``ego_path``, 1 m apart) to yield now, from every
        other vehicle's lane, planned route and speed."""
        ego = self.ego
        net = self._core.road.network
        others = []
        for v in self._core.road.vehicles:
            if v is ego or np.linalg.norm(v.position - ego.position) > rule.radius:
                continue
            others.append((_vehicle_route_points(v, net, rule.look_ahead), float(v.speed)))
        pos = np.asarray(ego.position, float)
        if rule.rear_threat(float(ego.speed), pos, others):  # stopping here would be the crash
            return False
        return rule.conflict(ego_path[: int(rule.look_ahead)], float(ego.speed), pos, others)

    def _make_core(self):
        o = self.options if self.spec_.kind != "urban" else self.options[self.options["layouts"][0]]
        steer = math.radians(float(o["max_steering_deg"]))
        acc = float(o["max_acceleration"])
        config = {
            "observation": {"type": "Kinematics"},
            "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True,
                       "acceleration_range": [-acc, acc], "steering_range": [-steer, steer], "clip": True},
            "simulation_frequency": self._sim_f,
            "policy_frequency": self._pol_f,
            "screen_width": int(o["render_size"]),
            "screen_height": int(o["render_size"]),
            "scaling": float(o["render_scaling"]),
            "centering_position": [0.5, 0.5],
            "offscreen_rendering": True,
        }
        # (the constructor builds one throw-away scene; reset() rebuilds it from the scenario seed)
        return _core_class()(self._build, config)

    def step(self, action):
        if self._core is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(ACTION_DIM), -1.0, 1.0)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action {action!r} is not finite")
        core, ego, opts = self._core, self.ego, self.layout_options
        # no reverse gear: braking stops the car (MetaDrive's behaviour)
        acc_max = float(opts["max_acceleration"])
        throttle = float(a[1])
        if ego.speed + throttle * acc_max * self.dt < 0.0:
            throttle = -max(ego.speed, 0.0) / (acc_max * self.dt)
        self._prev_pos = ego.position.copy()
        self._prev_heading = float(ego.heading)
        core.time += self.dt
        core._simulate(np.array([throttle, -a[0]]))
        if ego.speed < 0.0:
            ego.speed = 0.0
        self._last_action = a
        self._steps += 1
        self._manage_traffic()

        # route progress and eq. 4
        self._advance_route()
        lane, lon, lat = self._route_lane(self._k, ego.position)
        lon_prev, _ = lane.local_coordinates(self._prev_pos)
        r_drive = self.spec_.reward.c1 * (lon - lon_prev)
        if self.spec_.reward.lateral:  # MetaDrive's use_lateral_reward: progress off the lane centre pays less
            r_drive *= min(max(1.0 - 2.0 * abs(lat) / lane.width, 0.0), 1.0)
        r_speed = self.spec_.reward.c2 * max(ego.speed, 0.0) / float(opts["v_max"])
        last = self._k == len(self.layout.route) - 1
        success = bool(last and lon >= lane.length - float(opts["arrive_margin"]) and abs(lat) <= lane.width)
        crash = bool(ego.crashed)
        out_of_road = bool(not success and not self._box_on_road())
        r_term = terminal_reward(self.spec_.reward, success=success, crash=crash, out_of_road=out_of_road)
        terminated = success or crash or out_of_road
        timeout = (not terminated) and self._steps >= self.spec_.horizon
        reward = float(r_drive + r_speed + r_term)
        obs = self.observe()
        info = self._make_info(success, crash, out_of_road, timeout, r_drive, r_speed, r_term)
        return obs, reward, bool(terminated), bool(timeout), info

    def render(self):
        """An RGB frame (H, W, 3) from highway-env's renderer, offscreen, centred on the ego."""
        if self._core is None:
            self.reset()
        core = self._core
        if core.viewer is None:
            from highway_env.envs.common.graphics import EnvViewer

            # offscreen drawing needs no display, but pygame's display module must initialise: use SDL's
            # dummy driver where there is no display. highway-env then disables its viewer, so re-enable it.
            if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
                os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
            os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
            core.viewer = EnvViewer(core)
            core.viewer.enabled = True
        return core.render()

    def close(self):
        if self._core is not None:
            self._core.close()
            self._core = None

    # ------------------------------------------------------------------ internals
    def _make_info(self, success, crash, out_of_road, timeout, r_d, r_s, r_t) -> dict:
        return make_info(
            success=success, crash=crash, out_of_road=out_of_road, timeout=timeout,
            route_completion=self.route_completion(), reward_driving=r_d, reward_speed=r_s,
            reward_terminal=r_t,
            extra={"scenario_seed": np.int64(self.scenario_seed), "layout": self.layout.kind,
                   SEGMENT_KEY: self.layout.kind},
        )

    def _route_lane(self, k: int, pos: np.ndarray):
        """The lane of route road ``k`` the position is on (closest laterally) and its local coordinates."""
        lon, lat, length, _ = self._route_sets[k].local(pos[None])
        lon, lat = lon[0], lat[0]
        inside = (lon >= -1.0) & (lon <= length + 1.0)
        score = np.abs(lat) + np.where(inside, 0.0, 1e3)
        i = int(np.argmin(score))
        return self._route_lanes[k][i], float(lon[i]), float(lat[i])

    def _on_road(self, k: int, pos: np.ndarray) -> tuple[bool, float]:
        lon, lat, length, hw = self._route_sets[k].local(pos[None])
        on = (lon[0] >= 0.0) & (lon[0] <= length) & (np.abs(lat[0]) <= hw + 0.5)
        if not on.any():
            return False, 0.0
        i = int(np.argmax(on))
        return True, float(lon[0][i] - length[i])

    def _advance_route(self) -> None:
        pos = self.ego.position
        while self._k + 1 < len(self.layout.route):
            on_next, _ = self._on_road(self._k + 1, pos)
            if not on_next:
                break
            on_cur, to_end = self._on_road(self._k, pos)
            if on_cur and to_end < -1.0:
                break
            self._k += 1

    def route_completion(self) -> float:
        """Fraction of the route's length driven (reference = lane 0 of each road), in [0, 1]."""
        lane, lon, _ = self._route_lane(self._k, self.ego.position)
        ref_len = self._route_lanes[self._k][0].length
        d = self._cum[self._k] + min(max(lon / lane.length, 0.0), 1.0) * ref_len
        return _clip01(d / self._total)

    def _box_on_road(self) -> bool:
        ego = self.ego
        c, s = math.cos(ego.heading), math.sin(ego.heading)
        f = np.array([c, s]) * ego.LENGTH / 2
        r = np.array([-s, c]) * ego.WIDTH / 2
        p = ego.position
        corners = np.stack([p + f + r, p + f - r, p - f + r, p - f - r])
        return bool(self.lane_set.paved(corners, slack=0.05).all())

    def _manage_traffic(self) -> None:
        """Re-enters IDM vehicles that finished their route or stayed crashed, at a free spawn lane start."""
        road, layout, core = self._core.road, self.layout, self._core
        ego = self.ego
        for i, v in enumerate(road.vehicles):
            if v is ego:
                continue
            done = False
            if v.crashed:
                t0 = self._crash_time.setdefault(id(v), core.time)
                done = core.time - t0 >= _CRASH_CLEAR_S
            if not done and v.lane_index[1] in layout.terminal_nodes:
                lon, _ = v.lane.local_coordinates(v.position)
                done = lon >= v.lane.length - 1.0
            if not done:
                continue
            order = core.np_random.permutation(len(layout.respawn))
            for j in order:
                li = layout.respawn[int(j)]
                p0 = layout.net.get_lane(li).position(0.0, 0.0)
                if all(np.linalg.norm(o.position - p0) > 15.0 for o in road.vehicles if o is not v):
                    self._crash_time.pop(id(v), None)
                    road.vehicles[i] = self._make_npc(road, li, 0.0, core.np_random)
                    break

    # ------------------------------------------------------------------ observation
    def observe(self) -> np.ndarray:
        """The 259-dim observation of the current state (see the module docstring)."""
        ego, opts = self.ego, self.layout_options
        pos, h = ego.position, float(ego.heading)
        fwd = np.array([math.cos(h), math.sin(h)])
        right = np.array([-math.sin(h), math.cos(h)])
        k = self._k
        lanes = self._route_lanes[k]
        lane, lon, lat = self._route_lane(k, pos)
        obs = np.empty(OBS_DIM, np.float32)
        # ego state
        _, lat0 = lanes[0].local_coordinates(pos)
        width = sum(l.width for l in lanes)
        left = lat0 + lanes[0].width / 2
        obs[0] = _clip01(left / _TOTAL_WIDTH)
        obs[1] = _clip01((width - left) / _TOTAL_WIDTH)
        ref = lanes[-1]
        ref_lon, _ = ref.local_coordinates(pos)
        obs[2] = _clip01(math.sin(h - ref.heading_at(ref_lon)) / 2 + 0.5)
        vmax_kmh = float(opts["v_max"]) * 3.6
        obs[3] = _clip01((ego.speed * 3.6 + 1) / (vmax_kmh + 1))
        steer, throttle = self._last_action
        obs[4] = _clip01((steer + 1) / 2)
        obs[5] = _clip01((steer + 1) / 2)
        obs[6] = _clip01((throttle + 1) / 2)
        dh = abs((h - self._prev_heading + math.pi) % (2 * math.pi) - math.pi)
        obs[7] = _clip01(dh / self.dt)
        obs[8] = _clip01((lat * 2 / _MAX_LANE_WIDTH + 1) / 2)
        # navigation: the ends of the current and the next route road
        nxt = min(k + 1, len(self._route_lanes) - 1)
        for j, road_lanes in enumerate((lanes, self._route_lanes[nxt])):
            ref_lane = road_lanes[0]
            mid = (len(road_lanes) / 2 - 0.5) * ref_lane.width
            vec = ref_lane.position(ref_lane.length, mid) - pos
            norm = float(np.hypot(*vec))
            if norm > _NAVI_DIST:
                vec = vec / norm * _NAVI_DIST
            base = 9 + 5 * j
            obs[base] = _clip01((float(vec @ fwd) / _NAVI_DIST + 1) / 2)
            # sideways offset positive to the LEFT, as MetaDrive 0.4.3 computes it
            obs[base + 1] = _clip01((float(-(vec @ right)) / _NAVI_DIST + 1) / 2)
            if hasattr(ref_lane, "center"):
                span = _CURVE_RADIUS_MAX + len(road_lanes) * ref_lane.width
                obs[base + 2] = _clip01(ref_lane.radius / span)
                obs[base + 3] = 1.0 if ref_lane.clockwise else 0.0
                angle = abs(ref_lane.end_phase - ref_lane.start_phase)
                obs[base + 4] = _clip01((math.degrees(angle) / _CURVE_ANGLE_MAX + 1) / 2)
            else:
                obs[base + 2], obs[base + 3], obs[base + 4] = 0.0, 0.5, 0.5
        obs[19:] = self.lidar() / LIDAR_RANGE_M
        return obs

    def lidar(self) -> np.ndarray:
        """240 distances [m] (capped at 50 m), beam 0 along the nose, clockwise seen from above."""
        from mope.envs.highway_geometry import box_segments, cast_rays, near_segments

        ego = self.ego
        pos = np.asarray(ego.position, dtype=np.float64)
        others = [v for v in self._core.road.vehicles if v is not ego
                  and np.linalg.norm(v.position - pos) <= LIDAR_RANGE_M + 4.0]
        if others:
            boxes = box_segments(np.array([v.position for v in others], dtype=np.float64),
                                 np.array([v.heading for v in others], dtype=np.float64),
                                 np.array([v.LENGTH for v in others], dtype=np.float64),
                                 np.array([v.WIDTH for v in others], dtype=np.float64))
        else:
            boxes = np.zeros((0, 2, 2))
        segs = np.concatenate([near_segments(self.edges, pos, LIDAR_RANGE_M), boxes])
        return cast_rays(pos, float(ego.heading) + _BEAM_ANGLES, segs, LIDAR_RANGE_M)


def _vehicle_route_points(vehicle, network, length: float) -> np.ndarray:
    """``(n, 2)`` points 1 m apart along a highway-env vehicle's lane ahead of it, then the lanes of
    its planned ``route`` (the lanes its IDM will take), up to ``length`` metres."""
    lane = network.get_lane(vehicle.lane_index)
    s0 = float(lane.local_coordinates(vehicle.position)[0])
    lanes = [(lane, s0)]
    route = list(getattr(vehicle, "route", None) or [])
    if vehicle.lane_index in route:
        route = route[route.index(vehicle.lane_index) + 1:]
    for a, b, i in route:
        here = network.graph.get(a, {}).get(b)
        if not here:
            break
        # a planned route leaves the lane of a road open (None): the IDM keeps its lane number
        i = vehicle.lane_index[2] if i is None else i
        lanes.append((here[min(i, len(here) - 1)], 0.0))
    return lane_points(lanes, length, np.asarray(vehicle.position, dtype=float))


@functools.cache
def _yielding_road_class():
    """highway-env's ``RegulatedRoad`` (a vehicle on a lower-priority lane stops where a conflict with
    another vehicle is predicted within 3 s), except that a vehicle that stops yielding goes back to its
    own IDM target speed (``mope_target_speed``) rather than the lane's speed limit. Built lazily, so
    importing mope does not import highway-env."""
    from highway_env.road.regulation import RegulatedRoad

    class YieldingRoad(RegulatedRoad):
        def enforce_road_rules(self) -> None:
            yielding = [v for v in self.vehicles if getattr(v, "is_yielding", False)]
            super().enforce_road_rules()
            for v in yielding:  # released in this call: RegulatedRoad set the lane's speed limit
                if not v.is_yielding and hasattr(v, "mope_target_speed"):
                    v.target_speed = v.mope_target_speed

    return YieldingRoad


def _route_position_fn(net):
    """``RoadNetwork.position_heading_along_route`` for ``net``, with the lane id checked against the lane count
    of the road it is used on (highway-env checks the current road's, and fails where a road has fewer lanes)."""

    def head(route, current_lane_index):
        _from, _to, _id = route[0]
        if _id is None:
            _id = current_lane_index[2] if current_lane_index[2] < len(net.graph[_from][_to]) else 0
        return _from, _to, _id

    def position_heading_along_route(route, longitudinal, lateral, current_lane_index):
        lane_index = head(route, current_lane_index)
        while len(route) > 1 and longitudinal > net.get_lane(lane_index).length:
            longitudinal -= net.get_lane(lane_index).length
            route = route[1:]
            lane_index = head(route, current_lane_index)
        lane = net.get_lane(lane_index)
        return lane.position(longitudinal, lateral), lane.heading_at(longitudinal)

    return position_heading_along_route
