"""Synthetic scenes for the calibration tests: a pinhole camera looking down at a table and a held ellipsoid.

The depth is ray-cast analytically here (independent of the code under test): each pixel's ray is intersected
with the table plane and with the ellipsoid, and the nearest hit wins.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration import Intrinsics, RigidTransform


@dataclass(frozen=True)
class Scene:
    intrinsics: Intrinsics
    depth_m: np.ndarray  # (H, W) float32, NaN where nothing is hit
    is_object: np.ndarray  # (H, W) bool: pixel hit the ellipsoid
    T_camera_object: RigidTransform  # object (ellipsoid) frame -> camera optical frame
    T_camera_table: RigidTransform  # table frame (z up, plane z = 0) -> camera
    semi_axes_m: np.ndarray  # (3,) ellipsoid semi-axes in the object frame, centred at its origin


def _pixel_rays(intr: Intrinsics) -> np.ndarray:
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    return np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)


def render(
    intr: Intrinsics,
    T_camera_table: RigidTransform,
    T_camera_object: RigidTransform | None,
    semi_axes_m: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    rays = _pixel_rays(intr).reshape(-1, 3)  # z = 1: the parameter of a hit is its depth
    # table plane: normal n (camera frame), through point p0
    n = T_camera_table.apply_vectors(np.array([0.0, 0.0, 1.0]))
    p0 = T_camera_table.translation
    denom = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = (p0 @ n) / denom
    t_table[~(t_table > 0)] = np.inf
    t_obj = np.full(len(rays), np.inf)
    if T_camera_object is not None:
        inv = T_camera_object.inverse()
        o = inv.translation / semi_axes_m  # camera origin in the object frame, scaled to a unit sphere
        d = inv.apply_vectors(rays) / semi_axes_m
        a = np.sum(d * d, axis=1)
        b = 2 * d @ o
        c = o @ o - 1.0
        disc = b * b - 4 * a * c
        hit = disc >= 0
        t = np.full(len(rays), np.inf)
        t[hit] = (-b[hit] - np.sqrt(disc[hit])) / (2 * a[hit])
        t[~(t > 0)] = np.inf
        t_obj = t
    depth = np.minimum(t_table, t_obj)
    is_obj = np.isfinite(t_obj) & (t_obj <= t_table)
    depth[~np.isfinite(depth)] = np.nan
    return depth.reshape(intr.height, intr.width), is_obj.reshape(intr.height, intr.width)


@pytest.fixture
def intrinsics() -> Intrinsics:
    return Intrinsics(width=160, height=120, fx=140.0, fy=141.0, cx=79.3, cy=60.8, frame_id="camera_optical")


@pytest.fixture
def make_scene(intrinsics: Intrinsics) -> Callable[..., Scene]:
    """A camera 0.8 m above the table, tilted 20 deg, looking at an ellipsoid held 0.25 m above the table."""

    def make(*, with_object: bool = True, object_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Scene:
        # camera optical frame: z forward; table frame: z up. The camera looks down, tilted by 20 deg.
        R_table_cam = Rotation.from_euler("x", [[180.0 + 20.0]], degrees=True)[0]
        T_table_camera = RigidTransform(R_table_cam, np.array([0.0, -0.25, 0.8]))
        T_camera_table = T_table_camera.inverse()
        T_table_object = RigidTransform(
            Rotation.from_euler("zyx", [[30.0, 10.0, 5.0]], degrees=True)[0],
            np.array([0.02, 0.03, 0.25]) + np.asarray(object_offset_m),
        )
        T_camera_object = T_camera_table @ T_table_object
        axes = np.array([0.08, 0.04, 0.03])
        depth, is_obj = render(intrinsics, T_camera_table, T_camera_object if with_object else None, axes)
        return Scene(intrinsics, depth.astype(np.float32), is_obj, T_camera_object, T_camera_table, axes)

    return make
