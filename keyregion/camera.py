"""Pinhole camera over flat ground: intrinsics, UAV pose and the ground <-> image maps.

Conventions: the world is ENU (e east, n north, u up) with the ground plane u = 0; heading
is clockwise from north; the image has x right, y down and the optical axis z. Pixels are
(u, v) = (column, row) with (0, 0) the top-left image corner, so a centred principal point
is (W/2, H/2). A nadir camera with heading 0 has image-up = north and image-right = east.

All maps here are ideal pinhole maps: `Intrinsics.dist` is carried for undistortion
elsewhere, so pass undistorted pixel coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from numbers import Integral, Real
from typing import Any

import numpy as np
import numpy.typing as npt

# Nadir camera axes (columns x_c, y_c, z_c) in the body frame FRD (forward, right, down):
# image right = right wing, image down = backward (so image up = forward), optical axis = down.
BODY_FROM_NADIR_CAMERA = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
_ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _is_real(value: Any) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; `dist` holds OpenCV distortion coefficients, if any."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, Integral) or value <= 0:
                raise ValueError(f"camera {name} must be a positive integer, got {value!r}")
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not _is_real(value) or (name in ("fx", "fy") and value <= 0):
                kind = "a focal length > 0" if name in ("fx", "fy") else "a finite number"
                raise ValueError(f"camera {name} must be {kind} in pixels, got {value!r}")
        if self.dist is not None:
            iterable = isinstance(self.dist, (list, tuple, np.ndarray))
            dist = tuple(self.dist) if iterable else (self.dist,)
            if len(dist) not in (4, 5, 8, 12, 14) or not all(map(_is_real, dist)):
                raise ValueError(f"camera dist must be 4, 5, 8, 12 or 14 numbers, got {dist!r}")
            object.__setattr__(self, "dist", tuple(float(d) for d in dist))

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square pixels and a centred principal point, the usual unknown-calibration guess."""
        if not 0.0 < hfov_deg < 180.0:
            raise ValueError(f"hfov_deg must be in (0, 180), got {hfov_deg!r}")
        f = width / 2.0 / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width, height, f, f, width / 2.0, height / 2.0)

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the conventional name
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view, correct for an off-centre principal point too."""
        return math.degrees(
            math.atan(self.cx / self.fx) + math.atan((self.width - self.cx) / self.fx)
        )

    def to_json(self) -> dict[str, Any]:
        data: dict[str, Any] = {"width": int(self.width), "height": int(self.height)}
        data.update({k: float(getattr(self, k)) for k in ("fx", "fy", "cx", "cy")})
        if self.dist is not None:
            data["dist"] = list(self.dist)
        return data

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Intrinsics:
        if not isinstance(data, dict):
            raise ValueError(f"camera must be a JSON object, got {type(data).__name__}")
        keys = ("width", "height", "fx", "fy", "cx", "cy")
        missing = [k for k in keys if k not in data]
        if missing:
            raise ValueError(f"camera is missing key(s) {', '.join(missing)}")
        return cls(*(data[k] for k in keys), dist=data.get("dist"))


@dataclass(frozen=True)
class Pose:
    """Camera position in a LocalFrame plus vehicle attitude, angles in degrees.

    Attitude is aerospace ZYX: heading (yaw) clockwise from north, pitch positive nose-up,
    roll positive right-wing-down. `tilt_deg` is a fixed mount tilt of the optical axis from
    straight down toward the vehicle's forward direction.
    """

    e: float
    n: float
    height_m: float
    heading_deg: float
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    tilt_deg: float = 0.0

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if not _is_real(value):
                raise ValueError(f"pose {field.name} must be a finite number, got {value!r}")
        if self.height_m <= 0.0:
            raise ValueError(f"pose height_m must be above the ground (> 0), got {self.height_m}")

    @property
    def position(self) -> np.ndarray:
        """Camera centre (e, n, u) in metres."""
        return np.array([self.e, self.n, self.height_m], dtype=float)


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_enu_from_camera(pose: Pose) -> np.ndarray:
    """R_ec whose columns are the camera x, y, z axes expressed in ENU."""
    yaw, pitch, roll, tilt = np.radians(
        [pose.heading_deg, pose.pitch_deg, pose.roll_deg, pose.tilt_deg]
    )
    body_from_camera = _ry(tilt) @ BODY_FROM_NADIR_CAMERA
    ned_from_body = _rz(yaw) @ _ry(pitch) @ _rx(roll)
    return _ENU_FROM_NED @ ned_from_body @ body_from_camera


def _points(pts: npt.ArrayLike) -> np.ndarray:
    arr = np.asarray(pts, dtype=float)
    if arr.ndim not in (1, 2) or arr.shape[-1] != 2:
        raise ValueError(f"expected points of shape (N, 2) or (2,), got {arr.shape}")
    return arr


def _normalised(h: np.ndarray) -> np.ndarray:
    """Scale to H[2, 2] = 1 unless that entry is ~0 (the origin maps to infinity)."""
    return h / h[2, 2] if abs(h[2, 2]) > 1e-12 * np.abs(h).max() else h


def ground_to_image_homography(intr: Intrinsics, pose: Pose) -> np.ndarray:
    """H with (u, v, 1) ~ H (e, n, 1) for points on the ground plane."""
    r_ce = rotation_enu_from_camera(pose).T
    t = -r_ce @ pose.position
    return _normalised(intr.K @ np.column_stack([r_ce[:, 0], r_ce[:, 1], t]))


def image_to_ground_homography(intr: Intrinsics, pose: Pose) -> np.ndarray:
    """Inverse of :func:`ground_to_image_homography`; blind to the horizon, see image_to_ground."""
    return _normalised(np.linalg.inv(ground_to_image_homography(intr, pose)))


def apply_homography(h: np.ndarray, pts: npt.ArrayLike) -> np.ndarray:
    """Map (N, 2) or (2,) points through a 3x3 homography."""
    pts = _points(pts)
    q = pts.reshape(-1, 2) @ h[:, :2].T + h[:, 2]
    w = q[:, 2:]
    if np.any(np.abs(w) <= 1e-12 * np.abs(q).max(axis=1, keepdims=True)):
        raise ValueError("point(s) lie on the homography's vanishing line and map to infinity")
    return (q[:, :2] / w).reshape(pts.shape)


def image_to_ground(intr: Intrinsics, pose: Pose, uv: npt.ArrayLike) -> np.ndarray:
    """Ground (e, n) hit by the rays through image points (N, 2) or (2,).

    Rays are intersected with u = 0 directly, so a ray at or above the horizon (which a
    homography would silently send to a point behind the camera) raises ValueError.
    """
    uv = _points(uv)
    flat = uv.reshape(-1, 2)
    rays_cam = np.column_stack(
        [(flat[:, 0] - intr.cx) / intr.fx, (flat[:, 1] - intr.cy) / intr.fy, np.ones(len(flat))]
    )
    rays = rays_cam @ rotation_enu_from_camera(pose).T
    down = rays[:, 2] < -1e-12 * np.linalg.norm(rays, axis=1)
    if not np.all(down):
        raise ValueError(
            f"{np.count_nonzero(~down)} image point(s) are at or above the horizon; "
            "their rays never reach the ground"
        )
    scale = pose.height_m / -rays[:, 2]
    return (pose.position[:2] + scale[:, None] * rays[:, :2]).reshape(uv.shape)


def ground_to_image(intr: Intrinsics, pose: Pose, en: npt.ArrayLike) -> np.ndarray:
    """Image (u, v) of ground points (N, 2) or (2,); points behind the camera raise ValueError."""
    en = _points(en)
    flat = en.reshape(-1, 2)
    world = np.column_stack([flat, np.zeros(len(flat))]) - pose.position
    cam = world @ rotation_enu_from_camera(pose)
    if np.any(cam[:, 2] <= 0.0):
        raise ValueError(
            f"{np.count_nonzero(cam[:, 2] <= 0.0)} ground point(s) are behind the camera"
        )
    uv = np.column_stack(
        [intr.fx * cam[:, 0] / cam[:, 2] + intr.cx, intr.fy * cam[:, 1] / cam[:, 2] + intr.cy]
    )
    return uv.reshape(en.shape)


def gsd_m(intr: Intrinsics, pose: Pose, uv: npt.ArrayLike | None = None) -> float | np.ndarray:
    """Ground sampling distance (m/px) at image points, the principal point by default.

    It is sqrt|det J| of the image->ground map, i.e. the side of the ground square with the
    area of one pixel; for a homography det J = det H / w^3 in closed form.
    """
    uv = _points((intr.cx, intr.cy) if uv is None else uv)
    image_to_ground(intr, pose, uv)  # rejects points at or above the horizon
    h = image_to_ground_homography(intr, pose)
    w = uv.reshape(-1, 2) @ h[2, :2] + h[2, 2]
    gsd = np.sqrt(np.abs(np.linalg.det(h)) / np.abs(w) ** 3)
    return float(gsd[0]) if uv.ndim == 1 else gsd


def footprint(intr: Intrinsics, pose: Pose) -> np.ndarray:
    """Ground (e, n) of the image corners TL, TR, BR, BL as a (4, 2) array."""
    w, h = intr.width, intr.height
    return image_to_ground(intr, pose, np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]))


def ground_point_below(pose: Pose) -> np.ndarray:
    """Ground (e, n) straight below the camera."""
    return np.array([pose.e, pose.n], dtype=float)


def optical_axis_ground_point(intr: Intrinsics, pose: Pose) -> np.ndarray:
    """Ground (e, n) seen at the principal point; it drifts from the nadir when the camera tilts."""
    return image_to_ground(intr, pose, (intr.cx, intr.cy))


def pose_from_ground_homography(intr: Intrinsics, ground_to_image: np.ndarray,
                                visible_en: npt.ArrayLike = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (e, n, height) and rotation (camera from ENU) of a ground → image homography.

    Planar pose (Zhang 2000): K⁻¹H = s [r1 r2 t]; the scale comes from |r1| = |r2| = 1, the
    sign from a ground point the camera sees (`visible_en`) lying in front of it, and the
    nearest rotation from an SVD. A homography also carries the tilt that an IMU did not log.
    """
    b = np.linalg.inv(intr.K) @ ground_to_image
    b = b / math.sqrt(np.linalg.norm(b[:, 0]) * np.linalg.norm(b[:, 1]))
    if (b @ np.array([*np.asarray(visible_en, float), 1.0]))[2] < 0:
        b = -b
    u, _, vt = np.linalg.svd(np.column_stack([b[:, 0], b[:, 1], np.cross(b[:, 0], b[:, 1])]))
    rot = u @ vt
    centre = -rot.T @ b[:, 2]
    return np.array([centre[0], centre[1], abs(centre[2])]), rot


def heading_of(rot: np.ndarray) -> float:
    """Heading (deg, [0, 360)) of a camera from its rotation `rot` (camera from ENU, as
    `pose_from_ground_homography` gives it): the image's up is the airframe's forward."""
    forward = rot.T @ np.array([0.0, -1.0, 0.0])
    return math.degrees(math.atan2(forward[0], forward[1])) % 360.0


def imu_attitude(rot: np.ndarray, roll_deg: float, pitch_deg: float) -> np.ndarray:
    """ENU-from-camera rotation of a camera at the IMU's roll and pitch and the heading of `rot`."""
    return rotation_enu_from_camera(Pose(0.0, 0.0, 1.0, heading_of(rot), roll_deg, pitch_deg))


def axes_angle_deg(rot: np.ndarray, attitude: np.ndarray) -> float:
    """Angle between the optical axes of `rot` (camera from ENU) and `attitude` (ENU from camera):
    not just their tilts' difference (5° forward is not 5° back)."""
    return math.degrees(math.acos(float(np.clip(rot[2] @ attitude[:, 2], -1.0, 1.0))))
