"""Time-indexed trajectories the control loop samples at its own rate.

A chunk's action k is due at `source_stamp_ns + (k + 1) * dt` (ActionChunk.due_ns); between
actions the target is interpolated linearly. Switching from one trajectory to another goes through a `Blend`
whose weight rises as a smoothstep (zero slope at both ends), so the commanded position
never jumps and the velocity changes by at most 1.5 * |difference| / duration.
Each trajectory samples into its own preallocated buffer, so a control tick allocates
no arrays.
"""

from __future__ import annotations

import numpy as np

from gta_core.messages import ActionChunk

NEVER_NS = 2**63 - 1


class Trajectory:
    """A 7-vector target (6 joints rad + gripper m) as a function of wall time (ns)."""

    end_ns: int = NEVER_NS

    def sample(self, t_ns: int) -> np.ndarray:
        """The target at `t_ns`; the returned buffer is reused by the next call."""
        raise NotImplementedError

    def settled(self, t_ns: int) -> Trajectory:
        """The simplest trajectory equal to this one from `t_ns` on (a finished blend collapses)."""
        return self


class HoldTrajectory(Trajectory):
    """A fixed pose: what the loop commands when it has nothing valid to execute."""

    def __init__(self, pose: np.ndarray) -> None:
        self._pose = np.array(pose, dtype=np.float64)

    def sample(self, t_ns: int) -> np.ndarray:
        return self._pose


class ChunkTrajectory(Trajectory):
    """Linear interpolation between the actions of one chunk, indexed by wall time.

    Before the first action the first is held; after the last the last is held.
    """

    def __init__(self, chunk: ActionChunk) -> None:
        actions = np.asarray(chunk.actions, dtype=np.float64)
        if actions.ndim != 2 or actions.shape[1] != 7 or actions.shape[0] == 0:
            raise ValueError(f"chunk actions must be N x 7 with N >= 1, got shape {actions.shape}")
        self.chunk = chunk
        self._actions = actions
        self._deltas = np.diff(actions, axis=0) if len(actions) > 1 else np.zeros((0, 7))
        self._first_ns = chunk.due_ns(0)
        self._dt_ns = chunk.dt * 1e9
        self._last = len(actions) - 1
        self.end_ns = chunk.due_ns(self._last)
        self._out = np.empty(7)

    def position(self, t_ns: int) -> float:
        """Fractional action index at `t_ns`."""
        return (t_ns - self._first_ns) / self._dt_ns

    def sample(self, t_ns: int) -> np.ndarray:
        x = self.position(t_ns)
        if x <= 0.0:
            np.copyto(self._out, self._actions[0])
        elif x >= self._last:
            np.copyto(self._out, self._actions[self._last])
        else:
            k = int(x)
            np.multiply(self._deltas[k], x - k, out=self._out)
            np.add(self._out, self._actions[k], out=self._out)
        return self._out


def smoothstep(s: float) -> float:
    """3s^2 - 2s^3 on [0, 1]: zero slope at both ends."""
    if s <= 0.0:
        return 0.0
    if s >= 1.0:
        return 1.0
    return s * s * (3.0 - 2.0 * s)


class Blend(Trajectory):
    """Crossfade from `source` (the trajectory being executed) to `target` over `duration_s`."""

    def __init__(self, source: Trajectory, target: Trajectory, start_ns: int, duration_s: float) -> None:
        self.source = source
        self.target = target
        self._start_ns = start_ns
        self._duration_ns = max(duration_s, 1e-9) * 1e9
        self.end_ns = target.end_ns
        self._out = np.empty(7)

    def weight(self, t_ns: int) -> float:
        return smoothstep((t_ns - self._start_ns) / self._duration_ns)

    def sample(self, t_ns: int) -> np.ndarray:
        w = self.weight(t_ns)
        to = self.target.sample(t_ns)
        if w >= 1.0:
            return to
        frm = self.source.sample(t_ns)
        np.subtract(to, frm, out=self._out)
        np.multiply(self._out, w, out=self._out)
        np.add(self._out, frm, out=self._out)
        return self._out

    def settled(self, t_ns: int) -> Trajectory:
        if self.weight(t_ns) >= 1.0:
            return self.target.settled(t_ns)
        self.source = self.source.settled(t_ns)
        return self


__all__ = [
    "NEVER_NS",
    "Blend",
    "ChunkTrajectory",
    "HoldTrajectory",
    "Trajectory",
    "smoothstep",
]
