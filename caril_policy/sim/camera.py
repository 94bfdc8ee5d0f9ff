"""Heading-aligned cameras that warp a cached :class:`RoadRaster` with cv2 (no pygame, so any SDL driver works).

* :class:`FrontCamera`: a pinhole camera at the car's centre, ``HEIGHT`` metres above flat ground,
  pitched ``PITCH`` down, ``FOV`` horizontal field of view, square pixels. Flat ground makes the
  image-to-ground map a homography, so each frame is a few ``cv2.warpPerspective`` calls (one per
  band of rows, each from the raster's mipmap level that matches its ground resolution), a copied sky
  gradient above the horizon and a distance haze near it.
* :class:`BirdEyeCamera`: top-down, forward up, ``SPAN`` metres across, car centre at ``CAR_ROW`` of
  the height, the car drawn as a rectangle; one ``cv2.warpAffine`` per frame.

Images are RGB ``(H, W, 3)`` uint8, not mirrored: the driver's right is the image's right.
"""

import math

import cv2
import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from caril_policy.sim.raster import RoadRaster, road_raster
from caril_policy.sim.roads import RouteSpec

CAMERAS = ("front", "bev")


def _pose(position: np.ndarray, heading: float) -> np.ndarray:
    """Homogeneous map of ego ground coordinates (forward, right) [m] to world (x, y) [m]."""
    c, s = math.cos(heading), math.sin(heading)
    return np.array([[c, -s, position[0]], [s, c, position[1]], [0.0, 0.0, 1.0]])


class FrontCamera:
    HEIGHT = 1.6  # [m]
    PITCH = math.radians(12.0)
    FOV = math.radians(90.0)
    MAX_DISTANCE = 400.0  # rows whose ground lies farther away show sky [m]
    HAZE_DISTANCE = 120.0  # ground at distance d is blended 1 - exp(-d / HAZE_DISTANCE) into the haze [m]
    MIN_HAZE = 0.03  # rows hazed less than this are left untouched

    def __init__(self, raster: RoadRaster, image_size: tuple[int, int]):
        rows, cols = image_size
        self.raster = raster
        self.size = (rows, cols)
        focal = cols / 2 / math.tan(self.FOV / 2)
        cx, cy = (cols - 1) / 2, (rows - 1) / 2
        c, s, h = math.cos(self.PITCH), math.sin(self.PITCH), self.HEIGHT
        y = (np.arange(rows) - cy) / focal
        denominator = s + c * y  # ray's downward component per unit of optical depth
        distance = np.where(denominator > 0, h * (c - s * y) / np.maximum(denominator, 1e-12), np.inf)
        self.horizon = int(np.searchsorted(-distance, -self.MAX_DISTANCE))  # first ground row

        def image_to_ego(first_row: int) -> np.ndarray:
            """Image (col, row - first_row, 1) -> homogeneous ego ground (forward, right, 1)."""
            y0 = (first_row - cy) / focal
            return np.array(
                [
                    [0.0, -h * s / focal, h * (c - s * y0)],
                    [h / focal, 0.0, -h * cx / focal],
                    [0.0, c / focal, s + c * y0],
                ]
            )

        # mipmapping: each row samples the level whose texels are about one pixel wide on the ground
        texels = raster.pixels_per_metre * h / (focal * denominator[self.horizon :])
        level = np.clip(np.floor(np.log2(np.maximum(texels, 1.0))), 0, len(raster.levels) - 1).astype(int)
        starts = self.horizon + np.flatnonzero(np.diff(level, prepend=-1))
        stops = [*starts[1:], rows]
        self._bands = [
            (start, stop, raster.levels[k], raster.level_to_pixel(k), image_to_ego(start))
            for start, stop, k in zip(starts, stops, level[starts - self.horizon], strict=True)
        ]
        palette = raster.palette
        t = np.linspace(0.0, 1.0, self.horizon)[:, None, None]
        sky = (1 - t) * np.array(palette.sky_top) + t * np.array(palette.sky_horizon)
        self._sky = np.broadcast_to(sky, (self.horizon, cols, 3)).round().astype(np.uint8)
        haze = 1.0 - np.exp(-distance[self.horizon :] / self.HAZE_DISTANCE)
        self._haze_rows = int(np.count_nonzero(haze >= self.MIN_HAZE))
        weight = np.round(256 * haze[: self._haze_rows]).astype(np.uint16)[:, None, None]
        self._haze_keep = 256 - weight
        self._haze_add = weight * np.array(palette.sky_horizon, np.uint16)
        self._border = tuple(int(v) for v in palette.grass)

    def render(self, position: np.ndarray, heading: float) -> np.ndarray:
        rows, cols = self.size
        image = np.empty((rows, cols, 3), np.uint8)
        image[: self.horizon] = self._sky
        pose = _pose(position, heading)
        for start, stop, level, to_pixel, to_ego in self._bands:
            cv2.warpPerspective(
                level,
                to_pixel @ pose @ to_ego,
                (cols, stop - start),
                dst=image[start:stop],
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=self._border,
            )
        band = image[self.horizon : self.horizon + self._haze_rows]
        band[:] = (band * self._haze_keep + self._haze_add) >> 8
        return image


class BirdEyeCamera:
    SPAN = 32.0  # metres across the image width
    CAR_ROW = 0.75  # the car centre's row, as a share of the image height

    def __init__(self, raster: RoadRaster, image_size: tuple[int, int]):
        rows, cols = image_size
        self.raster = raster
        self.size = (rows, cols)
        scale = cols / self.SPAN  # [px / m]
        car_row, cx = self.CAR_ROW * (rows - 1), (cols - 1) / 2
        # image (col, row, 1) -> ego ground (forward, right, 1)
        self._image_to_ego = np.array(
            [[0.0, -1 / scale, car_row / scale], [1 / scale, 0.0, -cx / scale], [0.0, 0.0, 1.0]]
        )
        half_length, half_width = Vehicle.LENGTH / 2 * scale, Vehicle.WIDTH / 2 * scale
        self._car = (
            slice(round(car_row - half_length), round(car_row + half_length) + 1),
            slice(round(cx - half_width), round(cx + half_width) + 1),
        )
        self._car_color = raster.palette.car
        self._border = tuple(int(v) for v in raster.palette.grass)

    def render(self, position: np.ndarray, heading: float) -> np.ndarray:
        rows, cols = self.size
        to_raster = self.raster.world_to_pixel @ _pose(position, heading) @ self._image_to_ego
        image = cv2.warpAffine(
            self.raster.levels[0],
            to_raster[:2],
            (cols, rows),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=self._border,
        )
        image[self._car] = self._car_color
        return image


def front_raster_resolution(image_size: tuple[int, int]) -> float:
    """Raster pixels per metre for a front camera: finer for wider images, 6 to 16."""
    return float(min(16, max(6, round(image_size[1] / 10))))


def make_camera(kind: str, spec: RouteSpec, palette: str, image_size: tuple[int, int]) -> FrontCamera | BirdEyeCamera:
    """A camera of ``kind`` ("front" or "bev") over the cached raster of the road of route ``spec``."""
    if kind == "front":
        return FrontCamera(road_raster(spec, palette, front_raster_resolution(image_size)), image_size)
    if kind == "bev":
        # twice the image's own scale, so the bilinear warp never skips a marking
        resolution = 2 * image_size[1] / BirdEyeCamera.SPAN
        return BirdEyeCamera(road_raster(spec, palette, resolution), image_size)
    raise ValueError(f"unknown camera {kind!r}; valid choices: {', '.join(CAMERAS)}")
