"""A chunk's start pulled onto the measured state it was planned from, its later targets kept."""

import numpy as np
import pytest

from gta_app.runtime.anchoring import anchored
from gta_core.messages import ActionChunk, frozen_array

DT = 0.104
STATE = np.array([0.1, 1.2, -0.9, 0.1, 0.7, -0.1, 0.055])


def chunk_behind(offset: np.ndarray, n: int = 32) -> ActionChunk:
    """A chunk moving on at a steady pace from a start `offset` away from STATE."""
    velocity = np.array([0.05, -0.2, 0.1, 0.0, 0.1, 0.0, -0.02])
    actions = STATE + offset + (np.arange(n)[:, None] + 1) * DT * velocity
    return ActionChunk(1_000, 3, 1, DT, frozen_array(actions))


def test_the_start_lands_on_the_state_and_the_targets_past_the_fade_are_the_policys() -> None:
    offset = np.array([0.02, 0.05, -0.03, 0.0, -0.04, 0.01, 0.004])
    chunk = chunk_behind(offset)
    moved = anchored(chunk, STATE, fade_s=0.5)
    a = np.asarray(moved.actions)
    assert np.allclose(2 * a[0] - a[1], STATE)  # where it puts the arm at its observation: the measured state
    due = (np.arange(len(a)) + 1) * DT
    assert np.array_equal(a[due >= 0.5], np.asarray(chunk.actions)[due >= 0.5])  # later targets untouched
    shift = a - np.asarray(chunk.actions)
    assert np.allclose(shift[due < 0.5], (1 - due[due < 0.5] / 0.5)[:, None] * -offset)  # fading linearly
    assert (moved.source_stamp_ns, moved.reasoning_version, moved.epoch, moved.dt) == (1_000, 3, 1, DT)


@pytest.mark.parametrize("fade_s", [0.0, -1.0])
def test_no_fade_leaves_the_chunk_as_the_policy_wrote_it(fade_s: float) -> None:
    chunk = chunk_behind(np.full(7, 0.01))
    assert anchored(chunk, STATE, fade_s) is chunk
