"""`gta-app train`: the objective learns, runs resume exactly, checkpoints load and act, bad data is refused."""

from __future__ import annotations

import json
import random
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from recording_samples import arm_state
from safetensors.torch import load_file
from typer.testing import CliRunner

from gta_app.cli import app
from gta_app.policy.checkpoint import load_checkpoint
from gta_app.policy.cot import box_tag
from gta_app.policy.policy import Policy
from gta_app.policy.prompt import build_instruction, build_prompt, directive
from gta_app.sim_cot import frame_cot
from gta_app.training.augment import AUG_RATIO, MODES, augment, guidance_for
from gta_app.training.data import TrainingData
from gta_app.training.loop import NUM_ACTIONS, TrainSettings, train
from gta_app.training.objective import Objective, encode
from gta_core.messages import Frame, Guidance

SIDE = 128  # small views keep the steps fast
SETTINGS = TrainSettings(steps=4, batch_size=2, save_every=2, seed=3)


@pytest.fixture(scope="module")
def data(sim_export: Path) -> TrainingData:
    torch.set_num_threads(1)
    return TrainingData([sim_export.parent], NUM_ACTIONS)


def fixed_batch_loss(data: TrainingData, checkpoint: Path, base: Path) -> float:
    loaded = load_checkpoint(checkpoint, base)
    batch = [encode(loaded, s, s.task) for s in (data.sample(0), data.sample(len(data) - 1))]
    with torch.no_grad():
        return float(Objective(loaded)(batch, torch.Generator().manual_seed(0))["loss"])


def test_samples_follow_the_handler(data: TrainingData) -> None:
    sample = data.sample(0)
    assert sample.action.shape == (NUM_ACTIONS, 14) and not sample.action[:, 7:].any()
    expected = data.space.normalize(data.episodes[0].states[sample.frame])
    expected[6] = np.clip(expected[6], -1.0, 1.0)  # the gripper channel, clipped as the handler clips it
    assert np.allclose(sample.proprio[:7], expected, atol=1e-6)
    assert sample.cot_text.startswith("<|cot_start|><TASK>pick up the red cup</TASK>")
    assert max(frame for _, frame in data.index) < len(data.episodes[0].states) - 100


def test_training_steps_decrease_the_loss_on_a_fixed_batch(data: TrainingData, tmp_path: Path) -> None:
    settings = TrainSettings(steps=12, batch_size=2, save_every=1, seed=1, lr=3e-3, warmup_steps=1)
    train(data, tmp_path, settings, resize_short_side=SIDE)
    first = fixed_batch_loss(data, tmp_path / "ckpt-1", tmp_path / "base-model")
    last = fixed_batch_loss(data, tmp_path / "ckpt-12", tmp_path / "base-model")
    assert last < 0.8 * first, (first, last)


def test_resuming_gives_the_parameters_of_an_uninterrupted_run(data: TrainingData, tmp_path: Path) -> None:
    train(data, tmp_path / "whole", SETTINGS, resize_short_side=SIDE)

    def crash(progress) -> None:
        if progress.step == 3:  # after ckpt-2, before ckpt-4
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(data, tmp_path / "cut", SETTINGS, resize_short_side=SIDE, on_step=crash)
    assert not (tmp_path / "cut" / "ckpt-4").exists()
    train(data, tmp_path / "cut", SETTINGS, resize_short_side=SIDE)
    whole = load_file(str(tmp_path / "whole" / "ckpt-4" / "model.safetensors"))
    cut = load_file(str(tmp_path / "cut" / "ckpt-4" / "model.safetensors"))
    initial = load_file(str(tmp_path / "whole" / "ckpt-2" / "model.safetensors"))
    assert whole.keys() == cut.keys()
    assert all(torch.equal(whole[k], cut[k]) for k in whole)
    assert any(not torch.equal(whole[k], initial[k]) for k in whole)  # it did train past the cut
    # The loss history beside the checkpoints: step 3, logged before the crash and trained again
    # from ckpt-2, appears once, and every step's losses are the uninterrupted run's.
    history = {name: [json.loads(line) for line in (tmp_path / name / "losses.jsonl").read_text().splitlines()]
               for name in ("whole", "cut")}
    assert [h["step"] for h in history["cut"]] == [h["step"] for h in history["whole"]] == [1, 2, 3, 4]
    for kept, uninterrupted in zip(history["cut"], history["whole"], strict=True):
        assert {k: kept[k] for k in ("loss", "cot_loss", "action_loss", "lr")} == {
            k: uninterrupted[k] for k in ("loss", "cot_loss", "action_loss", "lr")}


def test_the_checkpoint_loads_strictly_and_acts(data: TrainingData, tmp_path: Path) -> None:
    last = train(data, tmp_path, TrainSettings(steps=1, batch_size=1, seed=0), resize_short_side=SIDE)
    config = json.loads((last / "config.json").read_text())
    assert config["joint_norm_stats"]["q01"] == data.joint_norm_stats["q01"] and config["resize_short_side"] == SIDE
    policy = Policy.load(last, tmp_path / "base-model", speculative=False)
    sample = data.sample(0)
    primary, wrist = (Frame(name, 1, 1, rgb) for name, rgb in (("primary", sample.primary), ("wrist", sample.wrist)))
    state = data.episodes[0].states[sample.frame]
    reasoning = policy.reason(primary, directive(sample.task, Guidance(), primary.size), version=1)
    chunk = policy.act(wrist, arm_state(1, state[:6], float(state[6])), reasoning)
    assert chunk.actions.shape == (NUM_ACTIONS, 7) and np.isfinite(chunk.actions).all()


def test_the_command_trains_and_refuses_bad_data(sim_export: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "run"
    ok = runner.invoke(app, ["train", str(sim_export.parent), "-o", str(out), "--steps", "2", "--batch-size", "1",
                             "--resize-short-side", str(SIDE), "--threads", "1"])
    assert ok.exit_code == 0, ok.output
    assert f"wrote {out / 'ckpt-2'}" in ok.output
    # Off a terminal, a plain line at the first step, then every 10 s, and at the last.
    assert re.findall(r"^step (\d+)/2: loss ", ok.output, re.MULTILINE) == ["1", "2"]

    other = tmp_path / "other"
    other.mkdir()
    meta = json.loads(sim_export.read_text())
    (other / "piper_joint_meta.json").write_text(json.dumps({k: v for k, v in meta.items() if k != "annotation_dir"}))
    (tmp_path / "bridge.json").write_text(json.dumps({**meta, "dataset_name": "Bridge"}))
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    cases = {
        (str(tmp_path / "nowhere"), "-o", str(tmp_path / "a")): "no such export meta",
        (str(other), "-o", str(tmp_path / "b")): "has no annotation_dir",
        (str(tmp_path / "bridge.json"), "-o", str(tmp_path / "c")): "dataset_name is 'Bridge'",
        (str(sim_export.parent), "-o", str(busy)): "is not empty and holds no `gta-app train` run",
        (str(sim_export.parent), "-o", str(out)): "holds a run: pass --resume",
        (str(sim_export.parent), "-o", str(out), "--resume", "--seed", "5", "--batch-size", "1",
         "--resize-short-side", str(SIDE)): "holds a run with other --seed;",
    }
    for args, message in cases.items():
        result = runner.invoke(app, ["train", *args, "--steps", "3"])
        assert result.exit_code == 2, (args, result.output)
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], (args, result.output)
    for name in "abc":
        assert not (tmp_path / name).exists()
    assert [p.name for p in busy.iterdir()] == ["notes.txt"]
    assert sorted(p.name for p in out.iterdir()) == ["base-model", "ckpt-2", "losses.jsonl", "train.json"]


def test_augmentation_writes_the_frames_guidance_in_the_reference_mode_mix(data: TrainingData) -> None:
    episode = data.episodes[0]
    frame, task = 30, episode.instruction
    cot = frame_cot(episode.annotation, frame, episode.gripper_2d)

    def written(mode: str) -> str:
        guidance = guidance_for(episode.annotation, frame, episode.gripper_2d, mode)
        return build_instruction(task, guidance, (640, 480))

    assert written("pick_box") == written("pick_and_place") == f"pick up the {box_tag(cot.pick[1])}"
    assert written("place_box") == task  # a pick has no place box
    point = re.fullmatch(r"pick up the red cup with affordance <\|affordance_2d_start\|>\((\d+),(\d+)\)"
                         r"<\|affordance_2d_end\|>", written("affordance_2d"))
    assert point and np.abs(np.subtract(tuple(map(int, point.groups())), cot.affordance)).max() <= 2
    path = ";".join(f"({x},{y})" for x, y in cot.gripper_path)
    assert written("gripper_path_2d") == (
        f"{task}, follow the gripper path <|gripper_path_2d_start|>{path}<|gripper_path_2d_end|>")

    rng, draws = random.Random(0), 4000
    kinds = Counter()
    for _ in range(draws):
        text = augment(task, episode.annotation, frame, episode.gripper_2d, rng)
        kinds["box" if "<|box_start|>" in text else "point" if "affordance" in text else
              "path" if "gripper_path" in text else "none"] += 1
    expected = {"box": AUG_RATIO * (MODES["pick_box"] + MODES["pick_and_place"]),
                "point": AUG_RATIO * MODES["affordance_2d"], "path": AUG_RATIO * MODES["gripper_path_2d"]}
    expected["none"] = 1 - sum(expected.values())
    for kind, share in expected.items():
        assert abs(kinds[kind] / draws - share) < 0.03, (kind, kinds)


def test_teacher_forced_features_are_the_reasoners_on_the_prompt(data: TrainingData, tiny_checkpoint) -> None:
    """The objective feeds the model as the runtime's reasoner does (image, M-RoPE positions, layers)."""
    loaded = load_checkpoint(*tiny_checkpoint)
    sample = data.sample(3)
    encoded = encode(loaded, sample, sample.task)
    policy = Policy(loaded, speculative=False)
    text = build_prompt(sample.task, loaded.image_preprocessor.num_tokens(encoded.primary))
    prompt = policy.reasoner.encode(sample.primary, text)
    _, step = policy.reasoner.prefill(prompt)
    with torch.no_grad():
        features = Objective(loaded).teacher_forced(encoded).features
    length = prompt.input_ids.shape[1]
    assert torch.equal(encoded.input_ids[0, :length], prompt.input_ids[0].cpu())
    assert torch.allclose(features[:length], step.features, rtol=1e-4, atol=1e-3)
