"""A chunk's start pulled onto the measured state it was planned from.

A flow-matching head predicts absolute joint targets, and a small one places the first of
them a few centimetres from where the arm is: the chunk starts behind (or beside) the arm.
Replanned every 0.1 s, such chunks each pull the arm back toward where it was, and the arm
hovers. Anchoring keeps the chunk's own motion and its goal: the offset between the measured
state and where the chunk puts the arm at its observation (its first action extrapolated back
one step; action k is due (k + 1) * dt after the observation) is added in full there and
fades linearly to nothing over `fade_s`, so the chunk moves on from the arm's real pose and
reaches the targets it predicts for later on.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from gta_core.messages import ActionChunk, frozen_array


def anchored(chunk: ActionChunk, state: np.ndarray, fade_s: float) -> ActionChunk:
    """`chunk` (N x 7 joint targets) with its start moved onto `state` (6 joints rad + gripper m)."""
    actions = np.asarray(chunk.actions, dtype=np.float64)
    if fade_s <= 0 or len(actions) < 2:
        return chunk
    at_observation = 2 * actions[0] - actions[1]
    weight = np.clip(1.0 - (np.arange(len(actions)) + 1) * chunk.dt / fade_s, 0.0, 1.0)
    return replace(chunk, actions=frozen_array(actions + weight[:, None] * (np.asarray(state) - at_observation)))
