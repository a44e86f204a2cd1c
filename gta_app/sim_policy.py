"""The simulated cell's trained policy, shipped in `gta_app/assets/`: what `run` and `eval`
use on the simulated cell when no checkpoint is given, so the quick start's episode goes
for the red cup. `bench/README.md` has the commands that trained it (layouts, then
demonstrations, both rendered offline) and evaluated it, and its figures."""

from __future__ import annotations

from pathlib import Path

from gta_app.config import AppConfig

ASSETS = Path(__file__).resolve().parent / "assets"
CHECKPOINT = ASSETS / "sim-cell-policy"  # config.json, state.json, model.safetensors
BASE_MODEL = ASSETS / "sim-cell-base-model"  # the Qwen3-VL config, tokenizer and preprocessor it was trained from


def with_sim_policy(config: AppConfig) -> AppConfig:
    """`config` with the shipped checkpoint where it names neither a checkpoint nor a base
    model (one named alone is the user's, and kept)."""
    if config.policy.checkpoint is not None or config.policy.base_model is not None:
        return config
    policy = config.policy.model_copy(update={"checkpoint": CHECKPOINT, "base_model": BASE_MODEL})
    return config.model_copy(update={"policy": policy})


def without_checkpoint(config: AppConfig) -> AppConfig:
    """`config` running the built-in tiny random model, whatever checkpoint it names."""
    policy = config.policy.model_copy(update={"checkpoint": None, "base_model": None})
    return config.model_copy(update={"policy": policy})
