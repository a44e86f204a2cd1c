"""Where a camera is and how it maps 3D points to pixels.

A camera is rigid either in the arm's base frame (the eye-to-hand primary camera) or on the
flange (the eye-in-hand wrist camera, which moves with the arm). Poses are 4x4 homogeneous
transforms in metres; the camera frame is the OpenCV optical frame (x right, y down, z
forward), so projection is exactly what `cv2.projectPoints` computes, distortion included.

A setup file stores each camera under `[cameras.<name>]` with its calibration in
`[cameras.<name>.calibration]`. Saving goes through tomlkit so the comments and every other
section of a hand-edited setup file survive a calibration run.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import tomlkit

from gta_core.messages import Intrinsics, frozen_array

Parent = Literal["base", "flange"]
PARENTS: tuple[str, ...] = ("base", "flange")
# Number of coefficients OpenCV's pinhole model takes for each supported distortion model.
DISTORTION_COEFFS: dict[str, tuple[int, ...]] = {
    "none": (0,),
    "plumb_bob": (0, 4, 5),  # k1 k2 p1 p2 [k3], as ROS names it
    "brown_conrady": (0, 4, 5),  # RealSense's name for the same model
    "rational_polynomial": (0, 8),  # k1 k2 p1 p2 k3 k4 k5 k6
}


def quaternion_to_matrix(xyzw: Any) -> np.ndarray:
    """Rotation matrix of a unit quaternion given as (x, y, z, w)."""
    x, y, z, w = (float(c) for c in xyzw)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(f"rotation_xyzw must be a unit quaternion, its norm is {norm:.4f}")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix, with w >= 0 so each rotation has one spelling."""
    r = np.asarray(rotation, dtype=np.float64)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s)
    else:
        i = int(np.argmax([r[0, 0], r[1, 1], r[2, 2]]))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-12))
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (r[j, i] + r[i, j]) / s
        v[k] = (r[k, i] + r[i, k]) / s
        q = (v[0], v[1], v[2], (r[k, j] - r[j, k]) / s)
    q = np.array(q) / np.linalg.norm(q)
    if q[3] < 0.0:
        q = -q
    return tuple(float(c) for c in q)  # type: ignore[return-value]


def pose_matrix(translation: Any, rotation_xyzw: Any) -> np.ndarray:
    """4x4 transform from a translation (m) and an (x, y, z, w) quaternion."""
    t = np.asarray(translation, dtype=np.float64)
    if t.shape != (3,):
        raise ValueError(f"translation_m needs 3 numbers, got {list(np.ravel(t))}")
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(rotation_xyzw)
    pose[:3, 3] = t
    return pose


def look_at(eye: Any, target: Any, up: Any = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Pose of an optical-frame camera at `eye` looking at `target`, image top towards `up`."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the viewing direction is parallel to `up`")
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    pose[:3, 3] = eye
    return pose


def _check_distortion(model: str, coeffs: tuple[float, ...]) -> None:
    if model not in DISTORTION_COEFFS:
        raise ValueError(f"distortion_model {model!r} is not supported; use one of {', '.join(DISTORTION_COEFFS)}")
    if len(coeffs) not in DISTORTION_COEFFS[model]:
        counts = " or ".join(str(n) for n in DISTORTION_COEFFS[model])
        raise ValueError(f"distortion_model {model!r} takes {counts} coefficients, got {len(coeffs)}")


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics plus the camera's pose in its parent frame ("base" or "flange")."""

    name: str
    intrinsics: Intrinsics
    parent: Parent
    T_parent_camera: np.ndarray  # 4x4, metres, read-only
    calibrated: str | None = None  # ISO date of the calibration that produced the pose
    residual_mm: float | None = None
    residual_deg: float | None = None

    def __post_init__(self) -> None:
        if self.parent not in PARENTS:
            raise ValueError(f"camera {self.name!r}: parent must be 'base' or 'flange', not {self.parent!r}")
        k = self.intrinsics
        if k.width <= 0 or k.height <= 0 or k.fx <= 0 or k.fy <= 0:
            raise ValueError(f"camera {self.name!r}: width, height, fx and fy must be positive, got {k}")
        _check_distortion(k.distortion_model, tuple(k.distortion))
        pose = np.asarray(self.T_parent_camera, dtype=np.float64)
        if pose.shape != (4, 4) or not np.allclose(pose[3], (0, 0, 0, 1)):
            raise ValueError(f"camera {self.name!r}: T_parent_camera must be a 4x4 homogeneous transform")
        if not np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6) or np.linalg.det(pose[:3, :3]) < 0:
            raise ValueError(f"camera {self.name!r}: the rotation of T_parent_camera is not a proper rotation")
        object.__setattr__(self, "T_parent_camera", frozen_array(pose))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraModel):
            return NotImplemented
        return (
            (self.name, self.intrinsics, self.parent, self.calibrated, self.residual_mm, self.residual_deg)
            == (other.name, other.intrinsics, other.parent, other.calibrated, other.residual_mm, other.residual_deg)
            and np.array_equal(self.T_parent_camera, other.T_parent_camera)
        )

    @property
    def camera_matrix(self) -> np.ndarray:
        k = self.intrinsics
        return np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        return np.asarray(self.intrinsics.distortion, dtype=np.float64)

    def with_pose(
        self,
        T_parent_camera: np.ndarray,
        *,
        calibrated: str | None = None,
        residual_mm: float | None = None,
        residual_deg: float | None = None,
    ) -> CameraModel:
        """The same camera at a new (calibrated) pose, with its provenance."""
        return replace(
            self,
            T_parent_camera=T_parent_camera,
            calibrated=calibrated,
            residual_mm=residual_mm,
            residual_deg=residual_deg,
        )

    def T_base_camera(self, T_base_flange: np.ndarray | None = None) -> np.ndarray:
        """Camera pose in the base frame; a flange camera needs the flange pose (from FK)."""
        if self.parent == "base":
            return np.array(self.T_parent_camera)
        if T_base_flange is None:
            raise ValueError(f"camera {self.name!r} rides on the flange: pass T_base_flange (flange_pose(q))")
        return np.asarray(T_base_flange, dtype=np.float64) @ self.T_parent_camera

    def to_camera(self, points_base: np.ndarray, T_base_flange: np.ndarray | None = None) -> np.ndarray:
        """Base-frame points (N x 3) expressed in the camera's optical frame."""
        T_camera_base = np.linalg.inv(self.T_base_camera(T_base_flange))
        pts = np.asarray(points_base, dtype=np.float64).reshape(-1, 3)
        return pts @ T_camera_base[:3, :3].T + T_camera_base[:3, 3]

    def project_camera(self, points_camera: np.ndarray) -> np.ndarray:
        """Pixels (N x 2) of camera-frame points; only meaningful for points with z > 0."""
        pts = np.ascontiguousarray(np.asarray(points_camera, dtype=np.float64).reshape(-1, 3))
        if len(pts) == 0:
            return np.zeros((0, 2))
        pixels, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.camera_matrix, self.dist_coeffs)
        return pixels.reshape(-1, 2)

    def project(self, points_base: np.ndarray, T_base_flange: np.ndarray | None = None) -> np.ndarray:
        """Pixels (N x 2) of base-frame points (N x 3), lens distortion included."""
        return self.project_camera(self.to_camera(points_base, T_base_flange))

    def pixel_ray(
        self, u: float, v: float, T_base_flange: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Back-project a pixel: (origin, unit direction) of its viewing ray in the base frame."""
        normalized = cv2.undistortPoints(
            np.array([[[u, v]]], dtype=np.float64), self.camera_matrix, self.dist_coeffs
        ).reshape(2)
        direction_camera = np.array([normalized[0], normalized[1], 1.0])
        T_base_camera = self.T_base_camera(T_base_flange)
        direction = T_base_camera[:3, :3] @ direction_camera
        return T_base_camera[:3, 3].copy(), direction / np.linalg.norm(direction)

    def pixel_on_plane(
        self, u: float, v: float, plane_z: float, T_base_flange: np.ndarray | None = None
    ) -> np.ndarray | None:
        """Base-frame point where a pixel's ray meets the horizontal plane z = plane_z (e.g. the
        table), or None when the ray runs parallel to it or meets it behind the camera."""
        origin, direction = self.pixel_ray(u, v, T_base_flange)
        if abs(direction[2]) < 1e-9:
            return None
        s = (plane_z - origin[2]) / direction[2]
        return origin + s * direction if s > 0 else None


# --- setup files --------------------------------------------------------------------------


def camera_model_from_table(name: str, camera: Mapping[str, Any]) -> CameraModel:
    """A CameraModel from one parsed `[cameras.<name>]` table (with its calibration subtable)."""
    where = f"[cameras.{name}.calibration]"
    calib = camera.get("calibration")
    if not isinstance(calib, Mapping):
        raise ValueError(f"[cameras.{name}] has no calibration table; expected {where}")
    missing = [k for k in ("parent", "fx", "fy", "cx", "cy", "translation_m", "rotation_xyzw") if k not in calib]
    if missing:
        raise ValueError(f"{where} is missing {', '.join(missing)}")
    try:
        intrinsics = Intrinsics(
            width=int(camera.get("width", 640)),
            height=int(camera.get("height", 480)),
            fx=float(calib["fx"]),
            fy=float(calib["fy"]),
            cx=float(calib["cx"]),
            cy=float(calib["cy"]),
            distortion_model=str(calib.get("distortion_model", "plumb_bob")),
            distortion=tuple(float(c) for c in calib.get("distortion", ())),
        )
        return CameraModel(
            name=name,
            intrinsics=intrinsics,
            parent=calib["parent"],
            T_parent_camera=pose_matrix(calib["translation_m"], calib["rotation_xyzw"]),
            calibrated=None if calib.get("calibrated") is None else str(calib["calibrated"]),
            residual_mm=None if calib.get("residual_mm") is None else float(calib["residual_mm"]),
            residual_deg=None if calib.get("residual_deg") is None else float(calib["residual_deg"]),
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from None


def calibration_table(model: CameraModel) -> dict[str, Any]:
    """The `[cameras.<name>.calibration]` content of a model, in the setup file's key order."""
    k = model.intrinsics
    table: dict[str, Any] = {
        "parent": model.parent,
        "fx": float(k.fx),
        "fy": float(k.fy),
        "cx": float(k.cx),
        "cy": float(k.cy),
        "distortion_model": k.distortion_model,
        "distortion": [float(c) for c in k.distortion],
        "translation_m": [round(float(c), 9) for c in model.T_parent_camera[:3, 3]],
        "rotation_xyzw": [round(c, 12) for c in matrix_to_quaternion(model.T_parent_camera[:3, :3])],
    }
    provenance = {"calibrated": model.calibrated, "residual_mm": model.residual_mm, "residual_deg": model.residual_deg}
    table.update({key: value for key, value in provenance.items() if value is not None})
    return table


def save_camera_model(path: str | Path, model: CameraModel) -> None:
    """Write a model into its `[cameras.<name>]` section of an existing setup file.

    Only width, height and the calibration table of that camera change; the camera must
    already be declared (driver, serial, fps) so a calibration never invents a device.
    """
    path = Path(path)
    document = tomlkit.parse(path.read_text())
    cameras = document.get("cameras")
    if cameras is None or model.name not in cameras:
        raise ValueError(
            f"{path}: no [cameras.{model.name}] section; declare the camera (driver, serial, width, "
            "height, fps) before saving its calibration"
        )
    camera = cameras[model.name]
    camera["width"] = model.intrinsics.width
    camera["height"] = model.intrinsics.height
    new = calibration_table(model)
    if "calibration" in camera:
        calib = camera["calibration"]
        for key in [k for k in calib if k not in new]:
            del calib[key]
        for key, value in new.items():
            calib[key] = value
    else:
        camera["calibration"] = new
    path.write_text(tomlkit.dumps(document))
