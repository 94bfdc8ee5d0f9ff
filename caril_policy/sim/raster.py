"""Palettes and the road raster: a route's road drawn once, top-down, in a rotated and scaled world frame.

The road is the route lane plus its left neighbour on asphalt that runs ``SHOULDER`` metres past the
outer edge lines. Every side of every lane is drawn from its highway-env ``LineType``: ``CONTINUOUS``
(and ``CONTINUOUS_LINE``) as a solid line, ``STRIPED`` as dashes of ``DASH_LENGTH`` every
``DASH_PERIOD`` metres, phased along the route so they run on across lane joints. Cameras warp the
raster with cv2 every step; drawing happens once per process and (route spec, palette, resolution) while cached.
"""

import dataclasses
import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from highway_env.road.lane import AbstractLane, LineType

from caril_policy.sim.roads import Route, RouteSpec, route_from_spec

RGB = tuple[int, int, int]

MARKING_WIDTH = 0.2  # [m]
DASH_LENGTH = 3.0  # [m]
DASH_PERIOD = 8.0  # [m]
SHOULDER = 0.5  # asphalt beyond the outer edge lines [m]
OVERLAP = 0.5  # polygons run this far past their lane's ends, so joints show no seams [m]
SAMPLE_STEP = 1.0  # polygon vertex spacing along a lane [m]
MARGIN = 3.0  # grass around the road's bounding box [m]
MIPMAP_LEVELS = 4
_SHIFT = 4  # fractional bits of cv2.fillPoly vertices


@dataclass(frozen=True)
class Palette:
    grass: RGB
    road: RGB
    marking: RGB
    sky_top: RGB
    sky_horizon: RGB  # also the haze colour of distant ground
    car: RGB


PALETTES: dict[str, Palette] = {
    "default": Palette(
        grass=(84, 126, 60),
        road=(98, 98, 104),
        marking=(238, 238, 228),
        sky_top=(105, 155, 225),
        sky_horizon=(200, 218, 238),
        car=(30, 80, 200),
    ),
    "dusk": Palette(
        grass=(34, 46, 32),
        road=(46, 46, 54),
        marking=(132, 128, 116),
        sky_top=(28, 30, 62),
        sky_horizon=(132, 92, 88),
        car=(150, 40, 40),
    ),
}


MAX_DUSK = 2.0  # how far past dusk a blend may go


def palette_colors(palette: str) -> Palette:
    """The colours of a named palette, or of a blend ``"dusk:<t>"``: the default palette moved a share ``t``
    (0 to :data:`MAX_DUSK`) of the way to dusk, channel by channel (``t`` > 1 goes on past dusk, darker;
    clipped to 0-255): the lighting shift axis. Raises a ValueError naming the valid choices otherwise."""
    if palette in PALETTES:
        return PALETTES[palette]
    name, _, share = palette.partition(":")
    try:
        t = float(share) if name == "dusk" else math.nan
    except ValueError:
        t = math.nan
    if not 0.0 <= t <= MAX_DUSK:
        raise ValueError(
            f"unknown palette {palette!r}; valid choices: {', '.join(PALETTES)} or dusk:<t>, t from 0 to {MAX_DUSK:g}"
        )
    day, dusk = PALETTES["default"], PALETTES["dusk"]
    mix = (1 - t) * np.array(dataclasses.astuple(day)) + t * np.array(dataclasses.astuple(dusk))
    return Palette(*(tuple(int(v) for v in row) for row in np.clip(np.round(mix), 0, 255)))


def check_palette(palette: str) -> None:
    """Raise a ValueError naming the valid choices for an unknown palette (see :func:`palette_colors`)."""
    palette_colors(palette)


@dataclass(frozen=True, eq=False)
class RoadRaster:
    """The road image at ``MIPMAP_LEVELS`` resolutions: ``levels[k]`` is ``cv2.pyrDown`` applied k times."""

    levels: tuple[np.ndarray, ...]  # (rows, cols, 3) uint8, read-only
    world_to_pixel: np.ndarray  # (3, 3) affine map (rotation, scale, shift) of world (x, y) to level-0 (col, row)
    pixels_per_metre: float  # of level 0
    palette: Palette

    def level_to_pixel(self, level: int) -> np.ndarray:
        """(3, 3) affine map of homogeneous world (x, y) to (col, row) of ``levels[level]``."""
        return np.diag([0.5**level, 0.5**level, 1.0]) @ self.world_to_pixel


def _strip(lane: AbstractLane, lateral: float, half_width: float, start: float, end: float) -> np.ndarray:
    """Polygon (N, 2) of the band ``lateral +- half_width`` along ``lane`` from ``start`` to ``end``."""
    s = np.linspace(start, end, max(math.ceil((end - start) / SAMPLE_STEP), 1) + 1)
    left = [lane.position(si, lateral - half_width) for si in s]
    right = [lane.position(si, lateral + half_width) for si in s[::-1]]
    return np.array(left + right)


def _road_polygons(route: Route, marking_width: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Asphalt and marking polygons (world coordinates) of every edge of the route's road."""
    width = route.lane_width
    half_line = marking_width / 2
    asphalt_lateral = -width / 2  # the middle of the route lane and its left neighbour
    asphalt_half = width + SHOULDER
    asphalt, markings = [], []
    dash_phase: dict[int, float] = {}  # distance driven along each lane id, for continuous dashes
    for _from, _to, _ in route.lane_indices:
        edge = route.network.graph[_from][_to]
        route_lane = edge[0]
        asphalt.append(_strip(route_lane, asphalt_lateral, asphalt_half, -OVERLAP, route_lane.length + OVERLAP))
        for lane_id, lane in enumerate(edge):
            for side, line in enumerate(lane.line_types):
                lateral = (side - 0.5) * width
                if line in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                    markings.append(_strip(lane, lateral, half_line, -OVERLAP, lane.length + OVERLAP))
                elif line == LineType.STRIPED:
                    phase = dash_phase.get(lane_id, 0.0)
                    first = math.ceil(phase / DASH_PERIOD) * DASH_PERIOD - phase
                    for start in np.arange(first - DASH_PERIOD, lane.length, DASH_PERIOD):
                        lo, hi = max(start, 0.0), min(start + DASH_LENGTH, lane.length)
                        if hi > lo:
                            markings.append(_strip(lane, lateral, half_line, lo, hi))
            dash_phase[lane_id] = dash_phase.get(lane_id, 0.0) + lane.length
    return asphalt, markings


def _fill(image: np.ndarray, polygons: list[np.ndarray], to_pixel: np.ndarray, color: RGB) -> None:
    """Fill each polygon on its own (one fillPoly call with several polygons would XOR their overlaps)."""
    for polygon in polygons:
        points = np.round((polygon @ to_pixel[:2, :2].T + to_pixel[:2, 2]) * (1 << _SHIFT)).astype(np.int32)
        cv2.fillPoly(image, [points], color, lineType=cv2.LINE_AA, shift=_SHIFT)


def _raster_frame(points: np.ndarray, pixels_per_metre: float) -> tuple[np.ndarray, tuple[int, int]]:
    """World -> level-0 pixel affine and (rows, cols) of the smallest box, over rotations in 15 deg
    steps, holding ``points`` and a ``MARGIN`` (a diagonal straight road needs no diagonal's area)."""
    best = None
    for angle in np.radians(np.arange(0, 180, 15)):
        c, s = math.cos(angle), math.sin(angle)
        rotation = np.array([[c, s], [-s, c]])
        local = points @ rotation.T
        low, high = local.min(axis=0) - MARGIN, local.max(axis=0) + MARGIN
        if best is None or np.prod(high - low) < best[0]:
            best = (np.prod(high - low), rotation, low, high)
    _, rotation, low, high = best
    to_pixel = np.eye(3)
    to_pixel[:2, :2] = pixels_per_metre * rotation
    to_pixel[:2, 2] = -pixels_per_metre * low
    cols, rows = np.ceil((high - low) * pixels_per_metre).astype(int)
    return to_pixel, (int(rows), int(cols))


@functools.lru_cache(maxsize=8)
def road_raster(spec: RouteSpec, palette: str, pixels_per_metre: float) -> RoadRaster:
    """The road of the route ``spec`` drawn top-down at ``pixels_per_metre`` (cached, read-only).

    Markings are at least one pixel wide, so they stay visible at coarse resolutions.
    """
    colors = palette_colors(palette)
    road = route_from_spec(spec)
    asphalt, markings = _road_polygons(road, max(MARKING_WIDTH, 1.0 / pixels_per_metre))
    to_pixel, (rows, cols) = _raster_frame(np.concatenate(asphalt), pixels_per_metre)
    image = np.empty((rows, cols, 3), np.uint8)
    image[:] = colors.grass
    _fill(image, asphalt, to_pixel, colors.road)
    _fill(image, markings, to_pixel, colors.marking)
    levels = [image]
    for _ in range(MIPMAP_LEVELS - 1):
        levels.append(cv2.pyrDown(levels[-1]))
    for level in levels:
        level.flags.writeable = False
    return RoadRaster(tuple(levels), to_pixel, float(pixels_per_metre), colors)
