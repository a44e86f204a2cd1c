"""The policy as the runtime sees it: `reason` on the primary view, `act` on the wrist view.

The two calls run on their own worker threads and devices. `reason` is the slow path
(prompt with the operator's guidance -> CoT -> features); `act` is the fast path that
combines the latest reasoning with a fresh wrist frame and the arm state into a chunk of
absolute targets. Model output never raises: a malformed CoT is parsed as far as it goes
and its problems are listed in `ReasoningState.cot.problems`. With `speculative` on,
`reason` decodes against the previous CoT of the same prompt and epoch (`speculative.py`):
the same tokens, in far fewer passes when the scene has not changed much.
"""

from __future__ import annotations

import copy
import dataclasses
import threading
import time
from pathlib import Path

import numpy as np
import torch

from drivers.piper.kinematics import flange_pose
from gta_app.messages import ActionChunk, ArmState, Frame, Guidance, ReasoningState, frozen_array
from gta_app.policy.action_space import rot6d_from_matrix
from gta_app.policy.checkpoint import LoadedCheckpoint, load_checkpoint
from gta_app.policy.cot import CoT, parse_cot
from gta_app.policy.flow import DEFAULT_STEPS, sample_actions
from gta_app.policy.prompt import build_instruction, build_prompt
from gta_app.policy.reasoner import STATIC_CACHE_TOKENS, Reasoner
from gta_app.policy.speculative import DraftStore
from gta_app.policy.tiny import cached_tiny_checkpoint
from gta_app.policy.vision import MODEL_IMAGE_SIZE, VisionEncoder

VIEWS = 2  # the primary view (into the VLM) and one wrist view (into the head)


class Policy:
    """A loaded GTA-VLA checkpoint with its reasoner and actor."""

    def __init__(self, loaded: LoadedCheckpoint, *, seed: int = 0, speculative: bool = True) -> None:
        if loaded.head.config.num_views != VIEWS:
            raise ValueError(
                f"the checkpoint was trained with num_views {loaded.head.config.num_views}; this app feeds "
                f"{VIEWS} (primary + wrist), and the head has no mask for missing views"
            )
        self.loaded = loaded
        self.head = loaded.head
        self.action_space = loaded.action_space
        self.reasoner = Reasoner(
            loaded.vlm, loaded.tokenizer, loaded.image_preprocessor,
            use_cot=loaded.use_cot, cot_max_length=loaded.cot_max_length, layers=loaded.feature_layers,
        )
        self.wrist_encoder = VisionEncoder(loaded.wrist_visual)
        self.actor_device = next(self.head.parameters()).device
        blank = np.zeros((MODEL_IMAGE_SIZE[1], MODEL_IMAGE_SIZE[0], 3), np.uint8)
        self.image_tokens = loaded.image_preprocessor.num_tokens(loaded.image_preprocessor(blank))
        self.feature_budget = self.head.vlm_token_budget(aux_tokens=self.image_tokens)
        # The console counts instruction tokens on its own thread: a fast tokenizer must not be
        # used by two threads at once ("Already borrowed"), so it counts with its own copy.
        self._counting_tokenizer = copy.deepcopy(self.reasoner.tokenizer)
        # Tokens of a prompt with an empty instruction: the image, the prompt frame, <|cot_start|>.
        frame = self._counting_tokenizer(build_prompt("", self.image_tokens), add_special_tokens=False)["input_ids"]
        self.prompt_frame_tokens = len(frame) + (1 if self.reasoner.use_cot else 0)
        offsets = self.action_space.action_offsets_s(self.num_actions)
        self._dt = float(offsets[0])  # the training chunk's sample interval (1/30 s for Piper data)
        self.generator = torch.Generator(device="cpu").manual_seed(seed)
        self._actor_lock = threading.Lock()
        self._features: tuple[int, int, torch.Tensor] | None = None  # (version, epoch, on actor device)
        self.speculative = speculative
        self._drafts = DraftStore()

    @classmethod
    def load(
        cls,
        checkpoint_dir: str | Path,
        base_model_dir: str | Path,
        *,
        reasoner_device: str = "cpu",
        actor_device: str = "cpu",
        dtype: torch.dtype | None = None,
        seed: int = 0,
        speculative: bool = True,
    ) -> Policy:
        """Load strictly from local files; raises `CheckpointError` saying what is wrong."""
        loaded = load_checkpoint(checkpoint_dir, base_model_dir, reasoner_device=reasoner_device,
                                 actor_device=actor_device, dtype=dtype)
        return cls(loaded, seed=seed, speculative=speculative)

    @classmethod
    def tiny(cls, seed: int = 0, *, reasoner_device: str = "cpu", actor_device: str = "cpu",
             cache_root: str | Path | None = None, speculative: bool = True) -> Policy:
        """The tiny random checkpoint (written once to the user cache), for sims and tests."""
        checkpoint_dir, base_dir = cached_tiny_checkpoint(seed, cache_root)
        return cls.load(checkpoint_dir, base_dir, reasoner_device=reasoner_device,
                        actor_device=actor_device, seed=seed, speculative=speculative)

    @property
    def action_mode(self) -> str:
        """`joint` (chunks are [N, 7] rad/m) or `ee6d` (chunks are [N, 10] poses, IK is the runtime's)."""
        return self.action_space.name

    @property
    def num_actions(self) -> int:
        return self.head.config.num_actions

    @property
    def checkpoint_id(self) -> str:
        return self.loaded.checkpoint_id

    @property
    def instruction_token_limit(self) -> int:
        """The most tokens an instruction may use: what one thought's KV cache leaves.

        The reasoner sizes its cache for one whole thought, `STATIC_CACHE_TOKENS` positions
        (preallocated on a GPU, where the decode step is captured once for that size): the
        image and prompt frame, the instruction, then a CoT of up to `cot_max_length` tokens.
        With the released checkpoints (64 image tokens, a 768-token CoT) that is 697 tokens.
        A longer instruction also makes every prefill slower and leaves the action head
        (which sees the first `feature_budget` tokens) nothing of the thought.
        """
        thought = self.reasoner.cot_max_length if self.reasoner.use_cot else 0
        return STATIC_CACHE_TOKENS - self.prompt_frame_tokens - thought

    def instruction_tokens(self, instruction: str) -> int:
        return len(self._counting_tokenizer(instruction, add_special_tokens=False)["input_ids"])

    def instruction_problem(self, instruction: str) -> str | None:
        """Why `instruction` cannot be sent to this model (too many tokens), or None."""
        tokens, limit = self.instruction_tokens(instruction), self.instruction_token_limit
        if tokens <= limit:
            return None
        thought = self.reasoner.cot_max_length if self.reasoner.use_cot else 0
        return (f"the instruction would be {tokens} tokens; this model takes at most {limit} "
                f"(one thought has {STATIC_CACHE_TOKENS} tokens of context: {self.prompt_frame_tokens} for the image "
                f"and the prompt frame, {thought} for the chain of thought)")

    @property
    def dt(self) -> float:
        """Seconds between consecutive actions of a chunk."""
        return self._dt

    def reason(self, frame: Frame, task: str, guidance: Guidance, *, version: int, epoch: int) -> ReasoningState:
        """Think about one primary frame. Bad task or guidance input raises ValueError.

        `timings` counts `forward_passes` and the `accepted_tokens` of `draft_tokens`.
        """
        height, width = frame.rgb.shape[:2]
        instruction = build_instruction(task, guidance, (width, height))
        prompt = build_prompt(instruction, self.image_tokens)
        draft = self._drafts.draft_for(epoch, prompt) if self.speculative else None
        thought = self.reasoner.think(frame.rgb, prompt, feature_budget=self.feature_budget, draft=draft)
        if self.speculative:
            self._drafts.remember(epoch, prompt, thought.token_ids)
        cot = parse_cot(thought.text) if self.reasoner.use_cot else CoT()  # no CoT was trained
        if self.reasoner.use_cot and not thought.finished:
            cot = dataclasses.replace(cot, problems=cot.problems + (
                f"stopped at cot_max_length ({self.reasoner.cot_max_length} tokens) without <|cot_end|>",))
        return ReasoningState(
            version=version,
            epoch=epoch,
            source_stamp_ns=frame.stamp_ns,
            instruction=instruction,
            cot_text=thought.text,
            cot=cot,
            features=thought.features,
            timings=thought.timings,
        )

    def act(self, wrist_frame: Frame, arm_state: ArmState, reasoning: ReasoningState, *,
            steps: int = DEFAULT_STEPS) -> ActionChunk:
        """One chunk from the wrist view, the arm state and the latest reasoning."""
        start = time.perf_counter()
        proprio = torch.from_numpy(self.action_space.normalize_proprio(self._state(arm_state)))
        with self._actor_lock:
            patches = self.loaded.image_preprocessor(wrist_frame.rgb)
            preprocessed = time.perf_counter()
            wrist = self.wrist_encoder(patches)
            features = self._actor_features(reasoning)
            self._sync()
            encoded = time.perf_counter()
            raw = sample_actions(
                self.head, features[None], wrist[None], proprio[None].to(self.actor_device),
                steps=steps, generator=self.generator, zeroed_channels=self.action_space.zeroed_channels,
            )
            actions = self.action_space.postprocess(raw[0])
        done = time.perf_counter()
        return ActionChunk(
            source_stamp_ns=wrist_frame.stamp_ns,
            reasoning_version=reasoning.version,
            epoch=reasoning.epoch,
            dt=self._dt,
            actions=frozen_array(actions),
            timings={
                "preprocess_ms": (preprocessed - start) * 1000.0,
                "vision_ms": (encoded - preprocessed) * 1000.0,
                "head_ms": (done - encoded) * 1000.0,
                "total_ms": (done - start) * 1000.0,
            },
        )

    def _state(self, arm_state: ArmState) -> np.ndarray:
        """The arm state in the action space's layout (joint: q + gripper; ee6d: flange pose)."""
        if self.action_mode == "joint":
            return np.append(np.asarray(arm_state.q, np.float64), arm_state.gripper_m)
        pose = arm_state.flange_pose if arm_state.flange_pose is not None else flange_pose(arm_state.q)
        return np.concatenate([pose[:3, 3], rot6d_from_matrix(pose[:3, :3]), [0.0]])

    def _actor_features(self, reasoning: ReasoningState) -> torch.Tensor:
        """The reasoning features on the actor's device, copied once per reasoning state."""
        key = (reasoning.version, reasoning.epoch)
        if self._features is None or self._features[:2] != key:
            features = reasoning.features.to(self.actor_device, non_blocking=True)
            if features.is_cuda:
                # Made on the reasoner's stream, read on this one: keep the allocator from reusing it early.
                features.record_stream(torch.cuda.current_stream(self.actor_device))
            self._features = (*key, features)
        return self._features[2]

    def _sync(self) -> None:
        """Wait for this thread's stream only: the reasoner may share the GPU on another stream."""
        if self.actor_device.type == "cuda":
            torch.cuda.current_stream(self.actor_device).synchronize()
