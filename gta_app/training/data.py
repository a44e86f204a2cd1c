"""Training samples from `gta-app export` output, drawn as the reference's piper_joint handler draws them.

Per episode (an HDF5 file of the meta's `datalist`, its annotation in `annotation_dir`):
frames 0 .. T - 101 are candidates (`index_candidates`); at frame k the proprio is the
normalised state at k / 30 s and the chunk is `num_actions` states evenly spaced over the
next 3.33 s (linear interpolation, clamped to the last frame), the gripper channel clipped
to [-1, 1], the right-arm half zeros (`build_left_right`, `action_slice`); a frame whose
first step does not move is skipped, as the handler skips static segments. The CoT is the
frame's chain of thought from the annotation (`sim_cot.frame_cot`).

LeRobot datasets (`training.lerobot_data`) give episodes of the same kind at their own fps,
with a task per frame and no chains of thought; data with and without chains of thought
do not train together (the reference, training the CoT, skips every sample without one).
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import h5py
import numpy as np

from gta_app.export import (CAMERA_KEYS, DATASET_NAME, DEG_PER_RAD, GRIPPER_2D, INSTRUCTION_ATTR, JOINT_STATES,
                            RAD_PER_DEG, RATE_HZ, TRAINING_HORIZON, joint_norm_stats)
from gta_app.policy.action_space import ACTION_DIMS, JointSpace
from gta_app.policy.cot import format_cot
from gta_app.sim_cot import frame_cot
from gta_app.training.augment import augment
from gta_core.names import CAMERA_ROLES

if TYPE_CHECKING:
    from gta_app.training.lerobot_data import LeRobotKeys
    from gta_app.training.patch_truth import Region

STATIC_EPS = 1e-5  # the handler's "skip static segments" threshold


class DataError(ValueError):
    """Training data that cannot be used; the message names the file and the reason."""


@dataclass(frozen=True)
class Episode:
    path: Path
    instruction: str
    states: np.ndarray  # [T, 7] physical (rad, m)
    annotation: dict  # empty: no chains of thought
    gripper_2d: np.ndarray | None  # [T, 2] primary-image pixels, None when not valid
    rate_hz: float = RATE_HZ
    tasks: tuple[str, ...] | None = None  # each frame's task; None: the instruction throughout
    views: Callable[[int], tuple[np.ndarray, np.ndarray]] | None = None  # a frame's (primary, wrist); None: the HDF5

    @property
    def horizon(self) -> int:
        """Frames after the last candidate: the handler's 100 at 30 Hz, the same span at this rate."""
        return math.ceil(TRAINING_HORIZON * self.rate_hz / RATE_HZ - 1e-9)

    def task(self, frame: int) -> str:
        return self.tasks[frame] if self.tasks is not None else self.instruction


@dataclass(frozen=True)
class Sample:
    """One training example before tokenisation and image preprocessing."""

    episode: int
    frame: int
    task: str
    cot_text: str
    primary: np.ndarray  # [H, W, 3] uint8
    wrist: np.ndarray | None  # None: a CoT-only sample, which trains no action
    proprio: np.ndarray  # [dim_action] float32, normalised
    action: np.ndarray  # [num_actions, dim_action] float32, normalised
    regions: tuple[Region, ...] = ()  # what the primary view shows where, where the truth is known
    picked: int | None = None  # which of `regions` the chain of thought picks


class Samples(Protocol):
    """What the training loop draws from: demonstrations, or the CoT-only layouts."""

    has_cot: bool
    joint_norm_stats: dict
    kinds: tuple[str, ...]  # the kinds of object the samples' regions name; () where they have none

    @property
    def source(self) -> list[str]: ...

    def __len__(self) -> int: ...

    def instruction(self, i: int, rng: random.Random) -> str: ...

    def sample(self, i: int) -> Sample: ...


def meta_path(path: Path) -> Path:
    """An export directory or its meta file -> the meta file."""
    path = Path(path)
    return path / f"{DATASET_NAME}_meta.json" if path.is_dir() else path


def _read_meta(path: Path) -> dict:
    if not path.is_file():
        raise DataError(f"{path}: no such export meta; pass a `gta-app export` directory "
                        f"or its {DATASET_NAME}_meta.json")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: not a readable JSON meta file ({exc})") from None
    if not isinstance(meta, dict) or meta.get("dataset_name") != DATASET_NAME:
        name = meta.get("dataset_name") if isinstance(meta, dict) else None
        raise DataError(f"{path}: dataset_name is {name!r}; `gta-app train` reads the {DATASET_NAME!r} "
                        "exports of `gta-app export`")
    if not meta.get("annotation_dir"):
        raise DataError(f"{path} has no annotation_dir: its episodes have no chains of thought to train on "
                        "(export recordings of the simulated cell)")
    return meta


def _read_episode(path: Path, annotation_dir: Path, meta: Path) -> Episode:
    annotation_path = annotation_dir / f"{path.stem}.json"
    if not annotation_path.is_file():
        raise DataError(f"{meta}: episode {path.name} has no annotation {annotation_path}")
    try:
        annotation = json.loads(annotation_path.read_text())
        with h5py.File(path, "r") as f:
            missing = [key for key in (JOINT_STATES, *CAMERA_KEYS.values()) if key not in f]
            if missing:
                raise DataError(f"{path}: not a {DATASET_NAME} episode (no {', '.join(missing)})")
            joints = f[JOINT_STATES][()]
            instruction = str(f.attrs.get(INSTRUCTION_ATTR, "")).strip()
            valid = bool(f.attrs.get("gripper_2d_valid", False)) and GRIPPER_2D in f
            gripper_2d = f[GRIPPER_2D][()] if valid else None
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: cannot read ({exc})") from None
    if joints.ndim != 2 or joints.shape[1] != 7:
        raise DataError(f"{path}: {JOINT_STATES} is {joints.shape}, expected [T, 7]")
    states = joints.astype(np.float64)
    states[:, :6] *= RAD_PER_DEG
    return Episode(path, instruction, states, annotation, gripper_2d)


class EpisodeSamples:
    """Whole episodes as (episode, frame) samples: the handler's candidate frames, chunks and views."""

    kinds: tuple[str, ...] = ()  # recorded views carry no truth of where things stand
    resize_short_side: int | None = None

    def __init__(self, episodes: list[Episode], stats: dict, num_actions: int, chunk_seconds: float,
                 has_cot: bool, where: str) -> None:
        self.episodes, self.num_actions, self.chunk_seconds = episodes, num_actions, chunk_seconds
        self.joint_norm_stats = stats
        self.space = JointSpace.from_stats(stats)
        self.has_cot = has_cot
        self.index = [(e, k) for e, episode in enumerate(self.episodes) for k in self._frames(episode)]
        if not self.index:
            raise DataError(f"{where}: no episode is longer than {TRAINING_HORIZON} frames "
                            f"({TRAINING_HORIZON / RATE_HZ:.1f} s) with motion, so there is nothing to train on")

    def _frames(self, episode: Episode) -> list[int]:
        frames = []
        for k in range(max(0, len(episode.states) - episode.horizon)):
            first_step = self.trajectory(episode, k)[:2]
            if np.abs(first_step[1] - first_step[0]).max() >= STATIC_EPS:
                frames.append(k)
        return frames

    def trajectory(self, episode: Episode, frame: int) -> np.ndarray:
        """[num_actions + 1, dim_action]: normalised states from frame's time over the chunk."""
        times = np.arange(len(episode.states)) / episode.rate_hz
        now = times[frame]
        at = np.linspace(now, min(now + self.chunk_seconds, times[-1]), self.num_actions + 1)
        left = np.column_stack([np.interp(at, times, column) for column in self.space.normalize(episode.states).T])
        left[:, -1] = np.clip(left[:, -1], -1.0, 1.0)
        out: np.ndarray = np.zeros((len(at), ACTION_DIMS["joint"]), np.float32)
        out[:, self.space.joint_indices] = left
        return out

    def __len__(self) -> int:
        return len(self.index)

    def instruction(self, i: int, rng: random.Random) -> str:
        """Sample i's instruction, with the interaction augmentation where it has an annotation to draw from."""
        e, frame = self.index[i]
        episode = self.episodes[e]
        if not episode.annotation:
            return episode.task(frame)
        return augment(episode.task(frame), episode.annotation, frame, episode.gripper_2d, rng)

    def sample(self, i: int) -> Sample:
        e, frame = self.index[i]
        episode = self.episodes[e]
        if episode.views is not None:
            primary, wrist = episode.views(frame)
        else:
            with h5py.File(episode.path, "r") as f:
                primary, wrist = (f[CAMERA_KEYS[c]][frame] for c in CAMERA_ROLES)
        cot = ""
        if episode.annotation:
            cot = format_cot(frame_cot(episode.annotation, frame, episode.gripper_2d,
                                       gripper_2d_valid=episode.gripper_2d is not None))
        trajectory = self.trajectory(episode, frame)
        return Sample(e, frame, episode.task(frame), cot, primary, wrist, trajectory[0], trajectory[1:])


class TrainingData(EpisodeSamples):
    """The episodes of one or more exports, as (episode, frame) samples."""

    def __init__(self, exports: list[Path], num_actions: int, chunk_seconds: float = JointSpace.chunk_seconds,
                 lerobot_keys: LeRobotKeys | None = None) -> None:
        if not exports:
            raise DataError("no training data given")
        # lazy: lerobot_data imports this module (DataError, Episode)
        from gta_app.training.lerobot_data import LeRobotKeys, is_lerobot_dataset, read_lerobot

        lerobot = [Path(p) for p in exports if is_lerobot_dataset(Path(p))]
        self.metas = [Path(p) if Path(p) in lerobot else meta_path(p) for p in exports]
        episodes: list[Episode] = []
        for root in lerobot:
            episodes += read_lerobot(root, lerobot_keys or LeRobotKeys())
        stats = None
        if lerobot:  # one normalisation over all of them, as ensure_norm_stats computes it
            stats = joint_norm_stats([np.column_stack([e.states[:, :6] * DEG_PER_RAD, e.states[:, 6]])
                                      for e in episodes])
        meta: dict = {}
        for path in (p for p in self.metas if p not in lerobot):
            meta = _read_meta(path)
            if stats is not None and any(meta["joint_norm_stats"][k] != stats[k] for k in ("q01", "q99")):
                raise DataError(f"{path}: its joint_norm_stats differ from {self.metas[0]}'s; export all recordings "
                                "together so one normalisation covers them (a gta-app export and a LeRobot "
                                "dataset never share one)")
            stats = meta["joint_norm_stats"]
            for episode in meta["datalist"]:
                episodes.append(_read_episode(Path(episode), Path(meta["annotation_dir"]), path))
        self.resize_short_side = meta.get("resize_short_side")
        where = ", ".join(map(str, self.metas))
        with_cot = [bool(e.annotation) for e in episodes]
        if any(with_cot) and not all(with_cot):
            raise DataError(f"{where}: some episodes have chains of thought and some do not; "
                            "train them separately (training the CoT, the reference skips every sample without one)")
        super().__init__(episodes, stats, num_actions, chunk_seconds, all(with_cot), where)  # type: ignore[arg-type]

    @property
    def source(self) -> list[str]:
        """What the run trains on, as its record names it."""
        return [str(p.resolve()) for p in self.metas]
