"""Road layouts of the highway-env backend, and the validation of the ``highway:`` scenario options.

Every layout is built from highway-env ``StraightLane`` / ``CircularLane`` objects in its world
frame (x right, y down on screen = a view from above, right-hand traffic; lane 0 of a road is its
leftmost lane, positive lateral offsets are to the driver's right, ``clockwise=True`` arcs turn
right). A layout fixes the ego's route (its destination is the end of the route's last road) and the
slots IDM vehicles may start in.

Exit roads are ``exit_length`` long and continue (as a separate road, off the ego's route) up to
``access_length``, so every arm is a two-way road of one length; the ego's destination is the end of
its ``exit_length`` exit road.

* ``intersection``: a 4-arm junction with one lane per direction (highway-env's own junction
  geometry: right-turn radius ``lane_width + 5``, left-turn radius one lane wider). The ego comes
  from the south and must turn **left** (to the west arm) across the oncoming stream, which enters
  from the north and goes straight on or turns (``npc_turns``). Only the oncoming approach carries
  traffic, so IDM vehicles never cross each other's paths (there is no right-of-way logic, see
  :mod:`mope.envs.highway_backend`).
* ``circular``: entry straight → one arc of ``radius`` (the centre line of the innermost lane,
  sampled per seed) over ``angle`` degrees, turning left or right (``directions``) → exit straight,
  ``lanes`` lanes in one direction with same-direction IDM traffic on all of them.
* ``roundabout``: a ``lanes``-lane ring (inner lane centre ``radius``) with 4 single-lane arms, each
  an approach straight + a tangent right-turn entry arc of ``entry_radius`` onto the outer ring lane,
  and a mirrored exit arc + exit straight. Counter-clockwise (seen from above) circulation, IDM
  traffic on the ring and on the other approaches. The ego enters from the south and leaves at exit
  ``exit`` (1 = first exit, to the east, 2 = north, 3 = west).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from mope.config import ConfigError

LAYOUT_KINDS = ("intersection", "circular", "roundabout")

_COMMON = dict(
    lane_width=3.5,  # m (MetaDrive's lane width)
    v_max=22.22,  # m/s: speed normaliser of the observation and of eq. 4's speed term (80 km/h, MetaDrive)
    max_acceleration=5.0,  # m/s²: action[1] = ±1 (highway-env ContinuousAction's default range)
    max_steering_deg=45.0,  # degrees: action[0] = ±1 (highway-env ContinuousAction's default range)
    ego_speed=[0.0, 5.0],  # m/s, initial ego speed range
    npc_speed=[6.0, 10.0],  # m/s, IDM target / initial speed range
    speed_limit=15.0,  # m/s, lane speed limit (caps IDM target speeds)
    slot_length=8.0,  # m between IDM spawn slots; each slot is filled with probability traffic_density
    max_vehicles=24,  # cap on IDM vehicles (speed)
    arrive_margin=5.0,  # m: success when the ego is this close to the end of its route
    render_size=600,  # px, square frame of render()
    render_scaling=4.0,  # px per m
)

DEFAULTS: dict[str, dict[str, Any]] = {
    "intersection": dict(
        _COMMON,
        access_length=100.0,  # m, length of each approach road
        exit_length=40.0,  # m, length of each exit road (the ego's destination is the end of the west one)
        ego_start=[40.0, 60.0],  # m along the south approach (the junction starts at access_length)
        turn_speed_limit=8.0,  # m/s, speed limit inside the junction
        npc_turns=["straight", "straight", "left"],  # routes of the oncoming IDM vehicles, drawn uniformly
        slot_length=6.0,
    ),
    "circular": dict(
        _COMMON,
        lanes=2,
        radius=[20.0, 25.0],  # m, centre line of the innermost lane, sampled per seed
        angle=[90.0, 135.0],  # degrees of arc, sampled per seed
        directions=["left", "right"],  # bend direction, drawn per seed
        entry_length=30.0,
        exit_length=40.0,
        ego_start=[5.0, 12.0],  # m along the entry road
    ),
    "roundabout": dict(
        _COMMON,
        lanes=2,
        radius=[20.0, 20.0],  # m, centre line of the inner ring lane, sampled per seed
        entry_radius=15.0,  # m, radius of the entry / exit arcs
        access_length=60.0,
        exit_length=40.0,
        ego_start=[5.0, 15.0],  # m along the south approach
        exit=2,  # 1: first exit (east), 2: second (north), 3: third (west)
        npc_speed=[6.0, 9.0],
        lane_width=4.0,
        # true: IDM vehicles entering the ring yield to ring traffic (highway-env's RegulatedRoad: the ring
        # lanes have priority 1, and a vehicle on a lower-priority lane stops where a conflict is predicted
        # within 3 s). false (default, every result so far): no right-of-way at the entries.
        npc_yield=False,
    ),
}
URBAN_DEFAULTS: dict[str, Any] = dict(layouts=list(LAYOUT_KINDS), intersection={}, circular={}, roundabout={})

_RANGE_KEYS = {"ego_speed", "npc_speed", "ego_start", "radius", "angle"}
_POSITIVE_KEYS = {"lane_width", "v_max", "max_acceleration", "max_steering_deg", "speed_limit", "slot_length",
                  "arrive_margin", "render_scaling", "access_length", "exit_length", "turn_speed_limit",
                  "entry_length", "entry_radius"}
_INT_KEYS = {"lanes": (1, 4), "max_vehicles": (0, 200), "render_size": (64, 4096), "exit": (1, 3)}
_BOOL_KEYS = {"npc_yield"}
_CHOICE_LIST_KEYS = {"npc_turns": ("straight", "left", "right"), "directions": ("left", "right"),
                     "layouts": LAYOUT_KINDS}


def _fail(key: str, message: str):
    raise ConfigError(f"config key `{key}`: {message}")


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def validate_options(name: str, kind: str, raw: Mapping[str, Any], prefix: str | None = None) -> dict[str, Any]:
    """Merges a scenario's ``highway:`` dict onto the defaults of ``kind`` and checks every value.

    Raises:
        ConfigError: naming ``scenarios.<name>.highway.<key>`` for an unknown key or a bad value.
    """
    prefix = prefix or f"scenarios.{name}.highway"
    raw = dict(raw or {})
    if kind == "urban":
        defaults = URBAN_DEFAULTS
    else:
        defaults = DEFAULTS[kind]
    unknown = sorted(set(raw) - set(defaults))
    if unknown:
        _fail(f"{prefix}.{unknown[0]}", f"unknown option(s) {unknown}; known options for a {kind} "
                                        f"scenario are {sorted(defaults)}")
    opts = {**defaults, **raw}
    if kind == "urban":
        out = {"layouts": opts["layouts"]}
        _check_value(prefix, "layouts", opts["layouts"])
        for sub in LAYOUT_KINDS:
            if not isinstance(opts[sub], Mapping):
                _fail(f"{prefix}.{sub}", f"got {opts[sub]!r}; give the {sub} layout's options as a mapping")
            out[sub] = validate_options(name, sub, opts[sub], prefix=f"{prefix}.{sub}")
        return out
    for key, value in opts.items():
        _check_value(prefix, key, value)
    return opts


def _check_value(prefix: str, key: str, value: Any) -> None:
    full = f"{prefix}.{key}"
    if key in _RANGE_KEYS:
        ok = (isinstance(value, (list, tuple)) and len(value) == 2 and all(_num(v) for v in value)
              and value[0] <= value[1] and value[0] >= 0)
        if not ok:
            _fail(full, f"got {value!r}; give a range [low, high] of numbers with 0 <= low <= high")
        if key in ("radius",) and value[0] <= 0:
            _fail(full, f"got {value!r}; a radius must be > 0")
    elif key in _POSITIVE_KEYS:
        if not (_num(value) and value > 0):
            _fail(full, f"got {value!r}; it must be a number > 0")
    elif key in _INT_KEYS:
        lo, hi = _INT_KEYS[key]
        if not (isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi):
            _fail(full, f"got {value!r}; it must be an integer in [{lo}, {hi}]")
    elif key in _BOOL_KEYS:
        if not isinstance(value, bool):
            _fail(full, f"got {value!r}; use true or false")
    elif key in _CHOICE_LIST_KEYS:
        choices = _CHOICE_LIST_KEYS[key]
        if not (isinstance(value, (list, tuple)) and value and all(v in choices for v in value)):
            _fail(full, f"got {value!r}; give a non-empty list of values from {list(choices)}")


# ----------------------------------------------------------------------------------------------
@dataclass
class Layout:
    """One episode's road and where things start.

    Attributes:
        kind: which layout (``intersection`` / ``circular`` / ``roundabout``).
        net: the highway-env ``RoadNetwork``.
        route: the ego's planned roads ``[(from, to), ...]``; the destination is the end of the last.
        ego_lane: lane index the ego starts on; ``ego_long`` / ``ego_speed`` its position / speed.
        slots: candidate IDM start positions ``(lane_index, longitudinal)``.
        destination: picks an IDM vehicle's destination node from its start lane and an RNG.
        respawn: lane indices where IDM vehicles that finished their route re-enter (at s = 0).
        terminal_nodes: nodes where IDM routes end.
        params: the sampled geometry (radius, angle, ...), for info and tests.
    """

    kind: str
    net: Any
    route: list
    ego_lane: tuple
    ego_long: float
    ego_speed: float
    slots: list
    destination: Callable
    respawn: list
    terminal_nodes: set
    params: dict = field(default_factory=dict)


def _rot(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def _uniform(rng, lo_hi) -> float:
    lo, hi = float(lo_hi[0]), float(lo_hi[1])
    return lo if hi <= lo else float(rng.uniform(lo, hi))


def _slots_on(net, lane_index, spacing: float, lo: float = 0.0, hi_margin: float = 5.0) -> list:
    lane = net.get_lane(lane_index)
    out = []
    s = lo + spacing / 2
    while s < lane.length - hi_margin:
        out.append((lane_index, float(s)))
        s += spacing
    return out


def build_intersection(o: Mapping[str, Any], rng) -> Layout:
    from highway_env.road.lane import CircularLane, LineType, StraightLane
    from highway_env.road.road import RoadNetwork

    w = float(o["lane_width"])
    right_r = w + 5.0
    left_r = right_r + w
    dist = right_r + w / 2  # distance of the junction mouth from the centre
    acc, ext = float(o["access_length"]), float(o["exit_length"])
    vlim, tlim = float(o["speed_limit"]), float(o["turn_speed_limit"])
    n, c, s = LineType.NONE, LineType.CONTINUOUS, LineType.STRIPED
    net = RoadNetwork()
    for k in range(4):
        th = math.pi / 2 * k  # arm 0 south, 1 west, 2 north, 3 east
        R = _rot(th)
        net.add_lane(f"o{k}", f"ir{k}", StraightLane(R @ [w / 2, dist + acc], R @ [w / 2, dist], width=w,
                                                     line_types=[s, c], speed_limit=vlim))
        net.add_lane(f"il{k}", f"ox{k}", StraightLane(R @ [-w / 2, dist], R @ [-w / 2, dist + ext], width=w,
                                                      line_types=[n, c], speed_limit=vlim))
        if acc > ext:  # the rest of the exit, so that every arm is a two-way road of one length
            net.add_lane(f"ox{k}", f"of{k}", StraightLane(R @ [-w / 2, dist + ext], R @ [-w / 2, dist + acc],
                                                          width=w, line_types=[n, c], speed_limit=vlim))
        net.add_lane(f"ir{k}", f"il{(k + 3) % 4}", CircularLane(R @ [dist, dist], right_r, th + math.pi,
                                                                th + 1.5 * math.pi, clockwise=True, width=w,
                                                                line_types=[n, n], speed_limit=tlim))
        net.add_lane(f"ir{k}", f"il{(k + 2) % 4}", StraightLane(R @ [w / 2, dist], R @ [w / 2, -dist], width=w,
                                                                line_types=[n, n], speed_limit=tlim))
        net.add_lane(f"ir{k}", f"il{(k + 1) % 4}", CircularLane(R @ [-left_r + w / 2, left_r - w / 2], left_r, th,
                                                                th - math.pi / 2, clockwise=False, width=w,
                                                                line_types=[n, n], speed_limit=tlim))
    route = [("o0", "ir0"), ("ir0", "il1"), ("il1", "ox1")]
    end = "of" if acc > ext else "ox"
    turn_dest = {"straight": f"{end}0", "left": f"{end}3", "right": f"{end}1"}
    turns = list(o["npc_turns"])
    slots = _slots_on(net, ("o2", "ir2", 0), float(o["slot_length"]), hi_margin=3.0)
    return Layout(
        kind="intersection", net=net, route=route, ego_lane=("o0", "ir0", 0),
        ego_long=_uniform(rng, o["ego_start"]), ego_speed=_uniform(rng, o["ego_speed"]), slots=slots,
        destination=lambda lane_index, r: turn_dest[turns[int(r.integers(len(turns)))]],
        respawn=[("o2", "ir2", 0)], terminal_nodes={f"{end}{k}" for k in range(4)},
        params={"junction_distance": dist},
    )


def build_circular(o: Mapping[str, Any], rng) -> Layout:
    from highway_env.road.lane import CircularLane, LineType, StraightLane
    from highway_env.road.road import RoadNetwork

    w = float(o["lane_width"])
    nl = int(o["lanes"])
    radius = _uniform(rng, o["radius"])
    angle = math.radians(_uniform(rng, o["angle"]))
    dirs = list(o["directions"])
    direction = dirs[int(rng.integers(len(dirs)))]
    lin, lout = float(o["entry_length"]), float(o["exit_length"])
    vlim = float(o["speed_limit"])
    c, s = LineType.CONTINUOUS, LineType.STRIPED
    net = RoadNetwork()
    for i in range(nl):
        lt = [c if i == 0 else s, c if i == nl - 1 else LineType.NONE]
        y = i * w
        net.add_lane("c0", "c1", StraightLane([0.0, y], [lin, y], width=w, line_types=lt, speed_limit=vlim))
        if direction == "right":  # clockwise seen from above: centre below (y down is to the right)
            r_i = radius + (nl - 1 - i) * w
            center = [lin, (nl - 1) * w + radius]
            arc = CircularLane(center, r_i, -math.pi / 2, -math.pi / 2 + angle, clockwise=True, width=w,
                               line_types=lt, speed_limit=vlim)
            heading = angle
        else:
            r_i = radius + i * w
            center = [lin, -radius]
            arc = CircularLane(center, r_i, math.pi / 2, math.pi / 2 - angle, clockwise=False, width=w,
                               line_types=lt, speed_limit=vlim)
            heading = -angle
        net.add_lane("c1", "c2", arc)
        start = arc.position(arc.length, 0.0)
        end = start + lout * np.array([math.cos(heading), math.sin(heading)])
        net.add_lane("c2", "c3", StraightLane(start, end, width=w, line_types=lt, speed_limit=vlim))
    ego_lane = ("c0", "c1", int(rng.integers(nl)))
    ego_long = _uniform(rng, o["ego_start"])
    slots = []
    sp = float(o["slot_length"])
    for road in (("c0", "c1"), ("c1", "c2"), ("c2", "c3")):
        for i in range(nl):
            for li, x in _slots_on(net, (*road, i), sp, hi_margin=3.0):
                if road == ("c0", "c1") and (li == ego_lane and x < ego_long + 15.0 or abs(x - ego_long) < 8.0):
                    continue
                slots.append((li, x))
    return Layout(
        kind="circular", net=net, route=[("c0", "c1"), ("c1", "c2"), ("c2", "c3")], ego_lane=ego_lane,
        ego_long=ego_long, ego_speed=_uniform(rng, o["ego_speed"]), slots=slots,
        destination=lambda lane_index, r: "c3", respawn=[("c0", "c1", i) for i in range(nl)],
        terminal_nodes={"c3"},
        params={"radius": radius, "angle_deg": math.degrees(angle), "direction": direction},
    )


def build_roundabout(o: Mapping[str, Any], rng) -> Layout:
    from highway_env.road.lane import CircularLane, LineType, StraightLane
    from highway_env.road.road import RoadNetwork

    w = float(o["lane_width"])
    nl = int(o["lanes"])
    radius = _uniform(rng, o["radius"])
    rho = float(o["entry_radius"])
    acc, ext = float(o["access_length"]), float(o["exit_length"])
    vlim = float(o["speed_limit"])
    r_out = radius + (nl - 1) * w
    xa = w / 2
    yc = math.sqrt((r_out + rho) ** 2 - (xa + rho) ** 2)
    beta = math.atan2(yc, xa + rho)
    if not (math.radians(46) < beta < math.radians(88)):
        raise ConfigError(
            f"config key `scenarios.<name>.highway.entry_radius`: with radius {radius}, {nl} lanes of {w} m and "
            f"entry_radius {rho} the entries meet the ring at {math.degrees(beta):.0f}° from the arm; it must be "
            "between 46° and 88°: make entry_radius smaller or the ring larger")
    n, c, s = LineType.NONE, LineType.CONTINUOUS, LineType.STRIPED
    net = RoadNetwork()
    for k in range(4):  # arm 0 south, 1 east, 2 north, 3 west (counter-clockwise seen from above)
        al = -math.pi / 2 * k
        R = _rot(al)
        net.add_lane(f"ao{k}", f"ai{k}", StraightLane(R @ [xa, yc + acc], R @ [xa, yc], width=w,
                                                      line_types=[s, c], speed_limit=vlim))
        net.add_lane(f"ai{k}", f"re{k}", CircularLane(R @ [xa + rho, yc], rho, al + math.pi, al + math.pi + beta,
                                                      clockwise=True, width=w, line_types=[n, c], speed_limit=vlim))
        net.add_lane(f"rx{k}", f"xi{k}", CircularLane(R @ [-(xa + rho), yc], rho, al - beta, al, clockwise=True,
                                                      width=w, line_types=[n, c], speed_limit=vlim))
        net.add_lane(f"xi{k}", f"xo{k}", StraightLane(R @ [-xa, yc], R @ [-xa, yc + ext], width=w,
                                                      line_types=[n, c], speed_limit=vlim))
        if acc > ext:  # the rest of the exit: every arm is a two-way road of one length
            net.add_lane(f"xo{k}", f"xf{k}", StraightLane(R @ [-xa, yc + ext], R @ [-xa, yc + acc], width=w,
                                                          line_types=[n, c], speed_limit=vlim))
        phi_x = math.pi - beta + al  # ring phase where the exit of arm k leaves
        phi_e = beta + al  # ring phase where the entry of arm k merges
        phi_x_next = math.pi - beta + al - math.pi / 2
        for i in range(nl):
            lt = [c if i == 0 else s, c if i == nl - 1 else n]
            r_i = radius + i * w
            # Ring lanes have right of way over the entries (priority 1), which only a RegulatedRoad
            # enforces (option npc_yield); on a plain Road the priority is unused.
            net.add_lane(f"rx{k}", f"re{k}", CircularLane([0.0, 0.0], r_i, phi_x, phi_e, clockwise=False, width=w,
                                                          line_types=lt, speed_limit=vlim, priority=1))
            net.add_lane(f"re{k}", f"rx{(k + 1) % 4}", CircularLane([0.0, 0.0], r_i, phi_e, phi_x_next,
                                                                    clockwise=False, width=w, line_types=lt,
                                                                    speed_limit=vlim, priority=1))
    ex = int(o["exit"])
    route = [("ao0", "ai0"), ("ai0", "re0")]
    for k in range(ex):
        route.append((f"re{k}", f"rx{k + 1}"))
        if k + 1 < ex:
            route.append((f"rx{k + 1}", f"re{k + 1}"))
    route += [(f"rx{ex}", f"xi{ex}"), (f"xi{ex}", f"xo{ex}")]
    sp = float(o["slot_length"])
    slots = []
    for k in range(4):
        if k != 0:
            slots += _slots_on(net, (f"ao{k}", f"ai{k}", 0), sp, hi_margin=3.0)
        for i in range(nl):
            slots += _slots_on(net, (f"rx{k}", f"re{k}", i), sp, hi_margin=2.0)
            slots += _slots_on(net, (f"re{k}", f"rx{(k + 1) % 4}", i), sp, hi_margin=2.0)

    def destination(lane_index, r):
        arm = lane_index[0][-1]
        choices = [j for j in range(4) if not (lane_index[0].startswith("ao") and str(j) == arm)]
        return f"{end}{choices[int(r.integers(len(choices)))]}"

    end = "xf" if acc > ext else "xo"

    return Layout(
        kind="roundabout", net=net, route=route, ego_lane=("ao0", "ai0", 0), ego_long=_uniform(rng, o["ego_start"]),
        ego_speed=_uniform(rng, o["ego_speed"]), slots=slots, destination=destination,
        respawn=[(f"ao{k}", f"ai{k}", 0) for k in range(4)], terminal_nodes={f"{end}{k}" for k in range(4)},
        params={"radius": radius, "entry_angle_deg": math.degrees(beta), "exit": ex},
    )


BUILDERS = {"intersection": build_intersection, "circular": build_circular, "roundabout": build_roundabout}
