"""Action spaces: how the head's raw output and the robot state map to physical units.

Matches `models/action_hub.py` and the Piper domain handlers of the GTA-VLA reference
(`datasets/domain_handler/piper_joint.py`, `datasets/domain_handler/piper.py`,
`datasets/domain_handler/base.py`, `datasets/utils.py`):

- The head always sees a two-arm vector (`dim_action` channels, the second arm zero) and
  a proprio vector of the same width (`dim_proprio = dim_action`).
- Proprio is the *current* state, encoded exactly like the training targets: the
  handler samples the trajectory at `num_actions + 1` times starting at "now", and
  `datasets/utils.py:action_slice` takes row 0 as proprio and rows 1.. as actions.
  So action `k` (0-based) of a chunk lies `(k + 1) * chunk_seconds / num_actions`
  after the observation.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

ACTION_DIMS: Mapping[str, int] = {"joint": 14, "ee6d": 20}
"""Width of the head's action vector per `action_mode` (two arms)."""

ARM_STATE_DIM = 7
"""One Piper arm: 6 joint angles (rad) + gripper opening (m)."""

MIN_NORM_RANGE = 1e-6
"""q99 - q01 below this is replaced by 1 when normalising (`piper_joint.py`)."""


def action_dim(action_mode: str) -> int:
    """Width of the head's action vector for `action_mode`, with a clear error."""
    try:
        return ACTION_DIMS[action_mode.lower()]
    except KeyError:
        raise ValueError(
            f"unsupported action_mode {action_mode!r}; supported: {sorted(ACTION_DIMS)}"
        ) from None


def _raw_as_numpy(raw: torch.Tensor | np.ndarray, dim_action: int) -> np.ndarray:
    """The head's output as float64 numpy, checked to end in `dim_action` channels.

    Post-processing runs in float64 on the host: the reference denormalises in the
    model dtype, where rounding a 1.5 rad result to bf16 alone costs up to 4 mrad.
    """
    if isinstance(raw, torch.Tensor):
        array = raw.detach().to("cpu", torch.float64).numpy()
    else:
        array = np.asarray(raw, np.float64)
    if array.ndim < 1 or array.shape[-1] != dim_action:
        raise ValueError(f"expected raw actions [..., {dim_action}], got shape {tuple(array.shape)}")
    return array


class ActionSpace(ABC):
    """Maps between robot units and the head's normalised vectors."""

    name: str
    dim_action: int
    zeroed_channels: tuple[int, ...] = ()
    """Channels the reference's `preprocess` zeroes in the noisy action at every step."""
    chunk_seconds: float
    """Span of a training chunk in the Piper handler (`qdur`), whatever `num_actions` is."""

    @property
    def dim_proprio(self) -> int:
        return self.dim_action

    def action_offsets_s(self, num_actions: int) -> np.ndarray:
        """Seconds after the observation at which each action of a chunk is due.

        The handler samples `num_actions + 1` points evenly over `chunk_seconds`; the
        first is the proprio, so action 0 lies one interval after the observation.
        """
        if num_actions < 1:
            raise ValueError(f"num_actions must be >= 1, got {num_actions}")
        return np.arange(1, num_actions + 1) * (self.chunk_seconds / num_actions)

    @abstractmethod
    def normalize_proprio(self, state: np.ndarray) -> np.ndarray:
        """The head's proprio vector [dim_proprio] (float32) for the current state."""

    @abstractmethod
    def postprocess(self, raw: torch.Tensor | np.ndarray) -> np.ndarray:
        """Raw head output [..., dim_action] -> one arm's actions in physical units."""


class JointSpace(ActionSpace):
    """`joint`: 6 joint angles (rad) + gripper (m), each scaled to [-1, 1] by q01/q99.

    Normalisation: `n = (x - q01) / range * 2 - 1` with `range = q99 - q01`, a range
    below 1e-6 replaced by 1 (`PiperJointHandler.__init__`). The proprio gripper
    channel is clipped to [-1, 1] like the training trajectories (`base.py`:
    `lseq[:, -1] = clamp(...)`). Post-processing is `JointActionSpace.postprocess`:
    `(n + 1) / 2 * (q99 - q01) + q01` with the *raw* range, so a dimension that never
    moved in the data stays at its recorded value whatever the head outputs.
    """

    name = "joint"
    dim_action = ACTION_DIMS["joint"]
    chunk_seconds = 3.33
    gripper_channel = 6

    def __init__(self, q01: Sequence[float], q99: Sequence[float], joint_indices: Sequence[int]):
        self.q01 = np.asarray(q01, np.float64)
        self.q99 = np.asarray(q99, np.float64)
        self.joint_indices = np.asarray(joint_indices, np.int64)
        span = self.q99 - self.q01
        self.norm_range = np.where(span < MIN_NORM_RANGE, 1.0, span)

    @classmethod
    def from_stats(cls, stats: Any) -> JointSpace:
        """Build from config.json `joint_norm_stats`, rejecting malformed stats by name."""
        if not isinstance(stats, Mapping):
            raise ValueError(f"joint_norm_stats must be an object, got {type(stats).__name__}")
        missing = [key for key in ("q01", "q99") if key not in stats]
        if missing:
            raise ValueError(f"joint_norm_stats is missing {missing} (needs q01 and q99)")
        q01 = _float_list(stats["q01"], "q01")
        q99 = _float_list(stats["q99"], "q99")
        indices = stats.get("joint_indices", list(range(len(q01))))
        if not isinstance(indices, list) or not all(
            isinstance(i, int) and not isinstance(i, bool) for i in indices
        ):
            raise ValueError(f"joint_norm_stats.joint_indices must be a list of integers, got {indices!r}")
        lengths = {"q01": len(q01), "q99": len(q99), "joint_indices": len(indices)}
        if set(lengths.values()) != {ARM_STATE_DIM}:
            raise ValueError(
                f"joint_norm_stats must hold {ARM_STATE_DIM} values each "
                f"(6 joints + gripper), got lengths {lengths}"
            )
        if len(set(indices)) != len(indices) or not all(0 <= i < cls.dim_action for i in indices):
            raise ValueError(
                f"joint_norm_stats.joint_indices must be distinct and in [0, {cls.dim_action}), got {indices}"
            )
        inverted = [i for i, (lo, hi) in enumerate(zip(q01, q99)) if hi < lo]
        if inverted:
            raise ValueError(f"joint_norm_stats has q99 < q01 at dimensions {inverted}")
        return cls(q01, q99, indices)

    def normalize(self, state: np.ndarray) -> np.ndarray:
        """[..., 7] physical values -> [..., 7] normalised values."""
        return (np.asarray(state, np.float64) - self.q01) / self.norm_range * 2.0 - 1.0

    def normalize_proprio(self, state: np.ndarray) -> np.ndarray:
        state = np.asarray(state, np.float64)
        if state.shape != (ARM_STATE_DIM,) or not np.all(np.isfinite(state)):
            raise ValueError(f"joint state must be 7 finite values (6 rad + gripper m), got {state!r}")
        proprio = np.zeros(self.dim_proprio, np.float64)
        proprio[self.joint_indices] = self.normalize(state)
        proprio[self.gripper_channel] = np.clip(proprio[self.gripper_channel], -1.0, 1.0)
        return proprio.astype(np.float32)

    def postprocess(self, raw: torch.Tensor | np.ndarray) -> np.ndarray:
        normalised = _raw_as_numpy(raw, self.dim_action)[..., self.joint_indices]
        return (normalised + 1.0) / 2.0 * (self.q99 - self.q01) + self.q01


class EE6DSpace(ActionSpace):
    """`ee6d`: [xyz (m), rot6d, gripper] per arm, not normalised.

    The gripper channel is a logit: the reference zeroes it in the proprio and the
    noisy action (`EE6DActionSpace.preprocess`) and applies a sigmoid at the output.
    For the Piper data (`piper.py`) the target is 1 when the opening is below 10 mm,
    so the output is the probability that the gripper is closed. rot6d is laid out as
    `datasets/utils.py:euler_to_rotate6d` builds the training targets, which is what a
    trained head reproduces: see `rot6d_from_matrix`.
    """

    name = "ee6d"
    dim_action = ACTION_DIMS["ee6d"]
    chunk_seconds = 1.0
    zeroed_channels = (9, 19)
    arm_dim = 10

    def normalize_proprio(self, state: np.ndarray) -> np.ndarray:
        state = np.asarray(state, np.float64)
        if state.shape != (self.arm_dim,) or not np.all(np.isfinite(state)):
            raise ValueError(f"ee6d state must be 10 finite values (xyz, rot6d, gripper), got {state!r}")
        proprio = np.zeros(self.dim_proprio, np.float64)
        proprio[: self.arm_dim] = state
        proprio[list(self.zeroed_channels)] = 0.0
        return proprio.astype(np.float32)

    def postprocess(self, raw: torch.Tensor | np.ndarray) -> np.ndarray:
        arm = _raw_as_numpy(raw, self.dim_action)[..., : self.arm_dim].copy()
        arm[..., 9] = 1.0 / (1.0 + np.exp(-arm[..., 9]))
        return arm


def _float_list(value: Any, name: str) -> list[float]:
    if not isinstance(value, list) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value
    ):
        raise ValueError(f"joint_norm_stats.{name} must be a list of finite numbers, got {value!r}")
    return [float(v) for v in value]


def build_action_space(config: Mapping[str, Any]) -> ActionSpace:
    """The action space a checkpoint's config.json describes (`action_mode`, stats)."""
    mode = config.get("action_mode", "ee6d")
    if not isinstance(mode, str):
        raise ValueError(f"action_mode must be a string, got {mode!r}")
    action_dim(mode)
    if mode.lower() == "joint":
        stats = config.get("joint_norm_stats")
        if stats is None:
            raise ValueError(
                "action_mode 'joint' needs joint_norm_stats in config.json to map actions to radians"
            )
        return JointSpace.from_stats(stats)
    return EE6DSpace()


# ----------------------------------------------------------------------------- rot6d


def rot6d_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """[..., 3, 3] -> [..., 6]: the first two columns, row-major.

    Layout [R00, R01, R10, R11, R20, R21], as `datasets/utils.py` builds ee6d targets
    (`as_matrix()[..., :, :2].reshape(6)`). `action_hub._rotate6d_to_matrix` reads
    [col0, col1] instead, but only in helpers the ee6d inference path never calls.
    """
    rotation = np.asarray(rotation, np.float64)
    return rotation[..., :, :2].reshape(rotation.shape[:-2] + (6,))


def matrix_from_rot6d(rot6d: np.ndarray) -> np.ndarray:
    """[..., 6] -> [..., 3, 3] rotation by Gram-Schmidt on the two stored columns."""
    rot6d = np.asarray(rot6d, np.float64)
    if rot6d.shape[-1] != 6:
        raise ValueError(f"rot6d must end in 6 values, got shape {rot6d.shape}")
    first, second = rot6d[..., 0::2], rot6d[..., 1::2]
    b1 = first / np.maximum(np.linalg.norm(first, axis=-1, keepdims=True), 1e-8)
    b2 = second - np.sum(b1 * second, axis=-1, keepdims=True) * b1
    b2 = b2 / np.maximum(np.linalg.norm(b2, axis=-1, keepdims=True), 1e-8)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def ee6d_to_poses(actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Post-processed ee6d actions [N, 10] -> (4x4 poses [N, 4, 4], gripper [N])."""
    actions = np.asarray(actions, np.float64)
    if actions.ndim != 2 or actions.shape[1] != EE6DSpace.arm_dim:
        raise ValueError(f"expected ee6d actions [N, 10], got shape {actions.shape}")
    poses = np.tile(np.eye(4), (len(actions), 1, 1))
    poses[:, :3, :3] = matrix_from_rot6d(actions[:, 3:9])
    poses[:, :3, 3] = actions[:, :3]
    return poses, actions[:, 9].copy()
