"""Analytic scenes with exact depth and normals, ray-cast under a pinhole camera.

Each surface intersects the camera rays in closed form and returns the hit
distance along the ray r = K⁻¹[u, v, 1] (whose z is 1, so the distance *is*
z-depth) and the analytic unit normal. :func:`render` keeps the nearest hit.
Used by the tests, the benchmarks and the built-in demo: the normals come
from the surface equations, never from a depth map, so they are an
independent ground truth for depth→normal fitting.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from recon.core.camera import Intrinsics, pixel_rays


class Surface(Protocol):
    def intersect(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (depth (H, W) with inf on a miss, normals (H, W, 3)) for (H, W, 3) rays."""


@dataclass(frozen=True)
class Plane:
    """Plane {X : normal · X = offset} (OpenCV camera frame, scene units)."""

    normal: tuple[float, float, float]
    offset: float

    def intersect(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = np.asarray(self.normal, dtype=np.float64)
        n = n / np.linalg.norm(n)
        offset = self.offset / np.linalg.norm(self.normal)
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = offset / denom
        t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
        return t, np.broadcast_to(n, rays.shape).copy()


@dataclass(frozen=True)
class Sphere:
    """Sphere of ``radius`` around ``center`` (OpenCV camera frame)."""

    center: tuple[float, float, float]
    radius: float

    def intersect(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = np.asarray(self.center, dtype=np.float64)
        a = np.einsum("hwc,hwc->hw", rays, rays)
        b = rays @ c
        disc = b * b - a * (c @ c - self.radius**2)
        with np.errstate(invalid="ignore"):
            t = (b - np.sqrt(disc)) / a
        t = np.where((disc >= 0) & (t > 0), t, np.inf)
        normals = (rays * np.where(np.isfinite(t), t, 0.0)[..., None] - c) / self.radius
        return t, normals


@dataclass(frozen=True)
class Paraboloid:
    """Height field z = apex_z + curvature · ((x - x0)² + (y - y0)²), seen from the camera."""

    apex: tuple[float, float, float]
    curvature: float

    def intersect(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x0, y0, z0 = self.apex
        k = self.curvature
        rx, ry = rays[..., 0], rays[..., 1]
        # t = z0 + k((t rx - x0)² + (t ry - y0)²)  ->  A t² + B t + C = 0
        qa = k * (rx * rx + ry * ry)
        qb = -2 * k * (rx * x0 + ry * y0) - 1.0
        qc = z0 + k * (x0 * x0 + y0 * y0)
        disc = qb * qb - 4 * qa * qc
        with np.errstate(divide="ignore", invalid="ignore"):
            root = np.sqrt(disc)
            # Numerically stable smaller root: 2C / (-B + sqrt(disc)).
            t = 2 * qc / (-qb + root)
        t = np.where((disc >= 0) & np.isfinite(t) & (t > 0), t, np.inf)
        x, y = t * rx, t * ry
        normals = np.stack([-2 * k * (x - x0), -2 * k * (y - y0), np.ones_like(x)], axis=-1)
        return t, normals


@dataclass(frozen=True)
class Box:
    """Axis-aligned box [lo, hi] (OpenCV camera frame), seen from outside or inside."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def intersect(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = lo / rays, hi / rays
        t_near_axis, t_far_axis = np.minimum(t0, t1), np.maximum(t0, t1)
        t_near, t_far = np.nanmax(t_near_axis, axis=-1), np.nanmin(t_far_axis, axis=-1)
        hit = t_far >= np.maximum(t_near, 0)
        inside = t_near <= 0  # camera inside the box: the exit face is visible
        t = np.where(hit, np.where(inside, t_far, t_near), np.inf)
        axis = np.where(inside, np.nanargmin(t_far_axis, axis=-1), np.nanargmax(t_near_axis, axis=-1))
        normals = np.zeros(rays.shape)
        np.put_along_axis(normals, axis[..., None], 1.0, axis=-1)
        return t, normals


def render(intrinsics: Intrinsics, surfaces: Sequence[Surface]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast ``surfaces`` and keep the nearest hit per pixel.

    Returns
    -------
    depth : (H, W) float64
        z-depth in scene units; NaN where no surface is hit.
    normals : (H, W, 3) float64
        Unit normals, OpenCV frame, facing the camera; 0 where no hit.
    hit : (H, W) bool
    """
    depth, normals, hit, _ = ray_cast(intrinsics, surfaces)
    return depth, normals, hit


def ray_cast(
    intrinsics: Intrinsics, surfaces: Sequence[Surface]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`render`, and the (H, W) index into ``surfaces`` of the surface each pixel sees (0 where none)."""
    rays = pixel_rays(intrinsics)
    depth = np.full(rays.shape[:2], np.inf)
    normals = np.zeros(rays.shape)
    nearest = np.zeros(rays.shape[:2], dtype=np.int64)
    for index, surface in enumerate(surfaces):
        t, n = surface.intersect(rays)
        closer = t < depth
        depth = np.where(closer, t, depth)
        normals = np.where(closer[..., None], n, normals)
        nearest[closer] = index
    hit = np.isfinite(depth)
    norm = np.linalg.norm(normals, axis=-1, keepdims=True)
    normals = np.where(hit[..., None], normals / np.where(norm > 0, norm, 1.0), 0.0)
    facing_away = np.einsum("hwc,hwc->hw", normals, rays) > 0
    normals = np.where(facing_away[..., None], -normals, normals)
    return np.where(hit, depth, np.nan), normals, hit, nearest


#: Scenes used by the scale/shift tests and benchmark (OpenCV frame, metres):
#: a room seen from inside, objects on a floor before a wall, an object close to the camera.
SCENES: dict[str, tuple[Surface, ...]] = {
    "room": (Box((-2.5, -1.5, -1.0), (2.5, 1.2, 6.0)), Sphere((0.8, 0.6, 3.5), 0.6)),
    "floor": (
        Plane((0, 1, 0), 1.0),
        Plane((0, 0, 1), 9.0),
        Sphere((-0.8, 0.4, 4.0), 0.6),
        Box((0.5, 0.2, 3.0), (1.5, 1.0, 4.5)),
    ),
    "object": (Sphere((0.0, 0.0, 0.9), 0.25), Box((-0.6, 0.15, 0.7), (0.6, 0.5, 1.6))),
}


def tilt_normals(normals: np.ndarray, degrees: float, seed: int) -> np.ndarray:
    """Tilt every unit normal by exactly ``degrees`` about a random axis perpendicular to it.

    Parameters
    ----------
    normals : (..., 3) float, unit length
    degrees : float
    seed : int
        Seed of the numpy generator that draws the axes.
    """
    axis = np.random.default_rng(seed).normal(size=normals.shape)
    axis -= (axis * normals).sum(-1, keepdims=True) * normals
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.radians(degrees)
    return normals * np.cos(angle) + axis * np.sin(angle)
