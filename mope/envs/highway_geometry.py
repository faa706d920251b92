"""Vectorised road geometry for the highway-env backend: paved-area tests, road edges, LiDAR.

All coordinates are highway-env's world frame: x to the right, **y down** on its screen, which is
a view from above (traffic keeps right), so headings grow *clockwise seen from above* and a lane's
positive lateral coordinate is to the driver's right.

Only :class:`StraightLane` and :class:`CircularLane` are supported (the mope layouts use nothing
else); both are handled in closed form, so no per-lane Python loop runs in the step.
"""

from __future__ import annotations

import math

import numpy as np

#: How far beyond a lane border a point is probed to decide whether that border is a road edge [m].
EDGE_PROBE_M = 0.3
#: Longest piece a lane border is cut into before the edge test (chord of an arc) [m].
EDGE_PIECE_M = 1.5


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


class LaneSet:
    """Arrays describing a list of highway-env lanes for vectorised local coordinates."""

    def __init__(self, lanes: list):
        from highway_env.road.lane import CircularLane, StraightLane

        self.lanes = list(lanes)
        s_idx, c_idx = [], []
        for i, lane in enumerate(self.lanes):
            if isinstance(lane, StraightLane) and type(lane) is StraightLane:
                s_idx.append(i)
            elif isinstance(lane, CircularLane):
                c_idx.append(i)
            else:
                raise TypeError(f"unsupported lane type {type(lane).__name__}; use StraightLane or CircularLane")
        self.s_idx = np.asarray(s_idx, dtype=np.int64)
        self.c_idx = np.asarray(c_idx, dtype=np.int64)
        sl = [self.lanes[i] for i in s_idx]
        cl = [self.lanes[i] for i in c_idx]
        self.s_start = np.array([l.start for l in sl], dtype=np.float64).reshape(-1, 2)
        self.s_dir = np.array([l.direction for l in sl], dtype=np.float64).reshape(-1, 2)
        self.s_lat = np.array([l.direction_lateral for l in sl], dtype=np.float64).reshape(-1, 2)
        self.s_len = np.array([l.length for l in sl], dtype=np.float64)
        self.s_hw = np.array([l.width / 2 for l in sl], dtype=np.float64)
        self.s_heading = np.array([l.heading for l in sl], dtype=np.float64)
        self.c_center = np.array([l.center for l in cl], dtype=np.float64).reshape(-1, 2)
        self.c_radius = np.array([l.radius for l in cl], dtype=np.float64)
        self.c_phase0 = np.array([l.start_phase for l in cl], dtype=np.float64)
        self.c_dir = np.array([l.direction for l in cl], dtype=np.float64)
        self.c_len = np.array([l.length for l in cl], dtype=np.float64)
        self.c_hw = np.array([l.width / 2 for l in cl], dtype=np.float64)

    def heading_at(self, lon: np.ndarray) -> np.ndarray:
        """(L,) lane headings at one longitudinal coordinate per lane (highway-env's ``heading_at``)."""
        out = np.empty(len(self.lanes))
        out[self.s_idx] = self.s_heading
        if len(self.c_idx):
            lc = lon[self.c_idx]
            out[self.c_idx] = self.c_phase0 + self.c_dir * lc / self.c_radius + np.pi / 2 * self.c_dir
        return out

    def closest_lane_fn(self, lane_ids: list):
        """A drop-in for ``RoadNetwork.get_closest_lane_index`` over these lanes (same distance, vectorised)."""

        def get_closest_lane_index(position, heading=None):
            lon, lat, length, _ = self.local(np.asarray(position, dtype=np.float64)[None])
            lon, lat = lon[0], lat[0]
            d = np.abs(lat) + np.maximum(lon - length, 0.0) + np.maximum(-lon, 0.0)
            if heading is not None:
                d = d + np.abs(_wrap(heading - self.heading_at(lon)))
            return lane_ids[int(np.argmin(d))]

        return get_closest_lane_index

    def local(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Local coordinates of ``points`` (M, 2) on every lane.

        Returns:
            longitudinal (M, L), lateral (M, L), lane length (L,), half width (L,), in the order of
            ``self.lanes`` (highway-env's own formulas, so they agree with ``lane.local_coordinates``).
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        n = len(self.lanes)
        lon = np.empty((len(p), n))
        lat = np.empty((len(p), n))
        if len(self.s_idx):
            d = p[:, None, :] - self.s_start[None]
            lon[:, self.s_idx] = np.einsum("mlk,lk->ml", d, self.s_dir)
            lat[:, self.s_idx] = np.einsum("mlk,lk->ml", d, self.s_lat)
        if len(self.c_idx):
            d = p[:, None, :] - self.c_center[None]
            phi = np.arctan2(d[..., 1], d[..., 0])
            rel = _wrap(phi - self.c_phase0[None])
            r = np.hypot(d[..., 0], d[..., 1])
            lon[:, self.c_idx] = self.c_dir[None] * rel * self.c_radius[None]
            lat[:, self.c_idx] = self.c_dir[None] * (self.c_radius[None] - r)
        length = np.empty(n)
        hw = np.empty(n)
        length[self.s_idx], hw[self.s_idx] = self.s_len, self.s_hw
        length[self.c_idx], hw[self.c_idx] = self.c_len, self.c_hw
        return lon, lat, length, hw

    def contains(self, points: np.ndarray, slack: float = 0.05) -> np.ndarray:
        """(M, L) bool: point m lies on lane l (0 <= long <= length, |lat| <= width / 2, ± slack)."""
        lon, lat, length, hw = self.local(points)
        return (lon >= -slack) & (lon <= length[None] + slack) & (np.abs(lat) <= hw[None] + slack)

    def paved(self, points: np.ndarray, slack: float = 0.05) -> np.ndarray:
        """(M,) bool: the point lies on some lane, i.e. on the paved area."""
        return self.contains(points, slack).any(axis=1)


def road_edges(lane_set: LaneSet) -> np.ndarray:
    """The road edges of a network as segments ``(S, 2, 2)`` (start, end points).

    A lane border (or a lane's start / end cap) is a road edge where the ground just beyond it is
    not on any lane. This finds the outline of the paved area for any layout built from straight
    and circular lanes, including junctions, merges and the island between an entry and an exit.
    Consecutive collinear pieces of a straight border are merged.
    """
    segs: list[np.ndarray] = []
    for lane in lane_set.lanes:
        length, hw = float(lane.length), float(lane.width) / 2
        n = max(1, int(math.ceil(length / EDGE_PIECE_M)))
        s = np.linspace(0.0, length, n + 1)
        sm = 0.5 * (s[:-1] + s[1:])
        straight = not hasattr(lane, "center")
        for side in (-1.0, 1.0):
            pts = np.array([lane.position(x, side * hw) for x in s])
            probe = np.array([lane.position(x, side * (hw + EDGE_PROBE_M)) for x in sm])
            keep = ~lane_set.paved(probe, slack=0.02)
            segs.extend(_pieces(pts, keep, merge=straight))
        # end caps: probe just before the start / after the end
        lat = np.linspace(-hw, hw, 5)
        latm = 0.5 * (lat[:-1] + lat[1:])
        for x, beyond in ((0.0, -EDGE_PROBE_M), (length, length + EDGE_PROBE_M)):
            pts = np.array([lane.position(x, y) for y in lat])
            probe = np.array([lane.position(beyond, y) for y in latm])
            keep = ~lane_set.paved(probe, slack=0.02)
            segs.extend(_pieces(pts, keep, merge=True))
    if not segs:
        return np.zeros((0, 2, 2))
    return np.stack(segs)


def _pieces(pts: np.ndarray, keep: np.ndarray, merge: bool) -> list[np.ndarray]:
    out = []
    i = 0
    n = len(keep)
    while i < n:
        if not keep[i]:
            i += 1
            continue
        if merge:
            j = i
            while j + 1 < n and keep[j + 1]:
                j += 1
            out.append(np.array([pts[i], pts[j + 1]]))
            i = j + 1
        else:
            out.append(np.array([pts[i], pts[i + 1]]))
            i += 1
    return out


def box_segments(centers: np.ndarray, headings: np.ndarray, lengths: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """The 4 sides of oriented boxes as segments ``(4N, 2, 2)``."""
    if len(centers) == 0:
        return np.zeros((0, 2, 2))
    c, s = np.cos(headings), np.sin(headings)
    fwd = np.stack([c, s], -1) * (lengths / 2)[:, None]
    right = np.stack([-s, c], -1) * (widths / 2)[:, None]
    corners = np.stack([
        centers + fwd + right, centers - fwd + right, centers - fwd - right, centers + fwd - right,
    ], axis=1)  # (N, 4, 2)
    nxt = np.roll(corners, -1, axis=1)
    return np.stack([corners, nxt], axis=2).reshape(-1, 2, 2)


def cast_rays(origin: np.ndarray, angles: np.ndarray, segments: np.ndarray, max_range: float) -> np.ndarray:
    """Distance along each ray (angle in the world frame) to the nearest segment, capped at ``max_range``."""
    dist = np.full(len(angles), float(max_range))
    if len(segments) == 0:
        return dist
    a, b = segments[:, 0], segments[:, 1]
    d = np.stack([np.cos(angles), np.sin(angles)], -1)  # (R, 2)
    e = b - a  # (S, 2)
    w = a - origin[None]  # (S, 2)
    denom = d[:, 0:1] * e[None, :, 1] - d[:, 1:2] * e[None, :, 0]  # (R, S)
    cwe = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0])[None]
    cwd = w[None, :, 0] * d[:, 1:2] - w[None, :, 1] * d[:, 0:1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cwe / denom
        u = cwd / denom
    ok = (np.abs(denom) > 1e-12) & (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
    t = np.where(ok, t, np.inf)
    return np.minimum(dist, t.min(axis=1))


def near_segments(segments: np.ndarray, origin: np.ndarray, radius: float) -> np.ndarray:
    """The segments that may lie within ``radius`` of ``origin`` (cheap bounding-circle cull)."""
    if len(segments) == 0:
        return segments
    mid = segments.mean(axis=1)
    half = 0.5 * np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1)
    return segments[np.linalg.norm(mid - origin[None], axis=1) <= radius + half]
