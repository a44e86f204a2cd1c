"""Sample messages and textured images for the recording, replay and recorder-bench code."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gta_app.messages import ArmState, Intrinsics


def textured_image(height: int, width: int, phase: float = 0.0) -> np.ndarray:
    """A camera-like RGB image: smooth gradients, stripes and fine noise (JPEG's real work),
    shifting with `phase` so consecutive frames differ like a moving scene."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    r = 127 + 90 * np.sin(x / 23.0 + phase) * np.cos(y / 31.0)
    g = 127 + 90 * np.sin((x + y) / 41.0 - phase)
    b = 255 * (x / max(width - 1, 1)) * (1 - y / max(height - 1, 1))
    rng = np.random.default_rng(int(phase * 1000) % 2**32)
    noise = rng.normal(0.0, 6.0, (height, width, 1)).astype(np.float32)
    image = np.clip(np.stack([r, g, b], axis=-1) + noise, 0, 255).astype(np.uint8)
    image.flags.writeable = False
    return image


def arm_state(stamp_ns: int, q: np.ndarray, gripper_m: float = 0.02) -> ArmState:
    return ArmState(stamp_ns=stamp_ns, q=np.asarray(q, dtype=np.float64), gripper_m=gripper_m,
                    enabled=(True,) * 7, ctrl_mode=1, arm_status=0)


INTRINSICS = Intrinsics(width=640, height=480, fx=605.5, fy=604.25, cx=318.75, cy=241.5,
                        distortion_model="plumb_bob", distortion=(0.1, -0.05, 0.001, 0.002, 0.0))


@dataclass(frozen=True)
class SampleCamera:
    """A camera model as the recorder sees it (name, intrinsics, parent, pose)."""

    name: str
    intrinsics: Intrinsics
    parent: str
    T_parent_camera: np.ndarray
