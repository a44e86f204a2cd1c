"""`gta-app train --sim-demos N`: the scripted expert's picks planned and rendered offline, as
the follower would move, each frame's chain of thought saying where its target is."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from drivers.piper.kinematics import MAX_JOINT_SPEED_RAD_S
from drivers.piper.sim import GRIPPER_SPEED_M_S
from drivers.sim.expert import plan_pick
from drivers.sim.scene import SimScene
from gta_app.cli import app
from gta_app.config import load_config
from gta_app.export import RATE_HZ
from gta_app.policy.checkpoint import load_checkpoint
from gta_app.policy.cot import parse_cot
from gta_app.policy.prompt import build_prompt, to_model_box
from gta_app.policy.reasoner import Reasoner
from gta_app.scene import camera_models, look_alike_name
from gta_app.scene_guidance import primary_box
from gta_app.sim_cot import SceneTruth, object_box, replay_poses
from gta_app.training.loop import NUM_ACTIONS, PATCH_TRUTH_STATE, STATE_FILE
from gta_app.training.objective import IGNORE, Objective, encode
from gta_app.training.sim_demos import CORRECTION, PAUSE_EPS, SQUEEZE_M, SimDemoData, follow
from gta_core.messages import Box, CoT

CONFIG = load_config()
SIZE = (CONFIG.cameras["primary"].width, CONFIG.cameras["primary"].height)
TABLE = CONFIG.scene.table_height_m
LIMITS = np.array(CONFIG.limits.max_velocity_rad_s)
EPISODES = 40


@pytest.fixture(scope="module")
def data() -> SimDemoData:
    return SimDemoData(CONFIG, EPISODES, NUM_ACTIONS)


def test_the_follower_moves_no_faster_than_the_arm_stops_on_the_object_and_never_pauses() -> None:
    layout = SimDemoData(CONFIG, 1, NUM_ACTIONS).demos[0].draw.layout
    obj = layout.objects[0]
    q0 = np.array(layout.start_q_rad)
    plan = plan_pick(obj, TABLE, q0, CONFIG.arm.fk_variant)
    unlimited = np.abs(np.diff(follow(plan, q0, 0.0, obj.width_m, 2.0)[0], axis=0))[:, :6].max(axis=0)
    assert (unlimited > LIMITS / RATE_HZ).any()  # the recorded expert's approach is faster than the app moves
    rows, targets = follow(plan, q0, 0.0, obj.width_m, plan.duration_s + 1.0, LIMITS)  # as fast as the app lets the arm move
    assert rows.shape == targets.shape and np.array_equal(rows[:, :6], targets[:, :6])
    assert np.allclose(rows[0], [*q0, 0.0])
    step = np.abs(np.diff(rows, axis=0))
    opened = int(np.argmax(targets[:, 6]))
    closed = opened + np.flatnonzero(np.isclose(targets[opened:, 6], obj.width_m - SQUEEZE_M))  # told to squeeze it
    assert (step[:, :6].max(axis=0) <= LIMITS / RATE_HZ + PAUSE_EPS).all()
    assert step[:, :6].max() <= MAX_JOINT_SPEED_RAD_S / RATE_HZ
    assert step[:, 6].max() <= GRIPPER_SPEED_M_S / RATE_HZ + PAUSE_EPS
    hold = round(RATE_HZ)  # the second after the plan's end
    moving = np.abs(np.diff(targets, axis=0))[: -hold].max(axis=1) > PAUSE_EPS
    assert moving.all()  # every row before it moves toward the next
    standing = np.flatnonzero(step[: -hold].max(axis=1) <= PAUSE_EPS)  # the state stands only while the fingers squeeze
    stopped = opened + int(np.flatnonzero(np.isclose(rows[opened:, 6], obj.width_m))[0])
    assert len(standing) and set(standing) <= set(range(stopped, closed[0]))
    assert step[-hold // 2 :].max() < PAUSE_EPS  # then it comes to rest and holds
    # The expert settles 0.2 s before closing and 0.2 s before lifting, and its fingers stand on the object a while.
    assert len(rows) - hold < (plan.duration_s - 0.5) * RATE_HZ
    assert len(closed) and targets[closed[0] :, 6].min() == pytest.approx(obj.width_m - SQUEEZE_M)
    assert np.allclose(rows[stopped:, 6], obj.width_m)  # stopped on it
    assert np.array_equal(rows[:stopped, 6], targets[:stopped, 6])  # the same until the fingers meet it
    assert np.abs(rows[-1, :6] - plan.at(plan.duration_s)[0]).max() < 1e-3  # settled where the plan ends


def test_every_episode_lifts_its_target(data: SimDemoData) -> None:
    corrected = 0
    for demo in data.demos:
        layout, states, events = demo.draw.layout, demo.states, []
        row = [0]
        scene = SimScene(layout.objects, TABLE, arm_state=lambda: (states[row[0], :6], float(states[row[0], 6])),
                         fk_variant=CONFIG.arm.fk_variant, on_event=events.append)
        for row[0] in range(len(states)):
            held = scene.update().held
        assert held == demo.draw.target
        assert (np.abs(np.diff(states[:, :6], axis=0)).max(axis=0) <= LIMITS / RATE_HZ + PAUSE_EPS).all()
        assert [e.message.split(" off the table")[0] for e in events if e.kind == "success"][0].startswith(
            f"lifted {demo.draw.target} ")
        corrected += np.abs(states[0, :6] - np.array(layout.start_q_rad)).max() > 0.05
    assert abs(corrected / EPISODES - CORRECTION) < 0.2  # some start part-way to another object


def test_each_frame_names_its_target_by_what_the_image_shows_and_boxes_it_where_it_is(data: SimDemoData) -> None:
    camera = camera_models(CONFIG)["primary"]
    checked = set()
    for i in range(0, len(data), len(data) // 60):
        e, frame = data.index[i]
        demo, sample = data.demos[e], data.sample(i)
        layout, target = demo.draw.layout, demo.draw.target
        truth = SceneTruth(layout.objects, TABLE, camera, CONFIG.arm.fk_variant)
        poses = replay_poses(truth, demo.states)[frame]
        cot = parse_cot(sample.cot_text)
        words = look_alike_name(CONFIG.scene.objects, target)
        assert cot == CoT(pick=cot.pick, affordance=cot.affordance) and sample.task == f"pick the {words}"
        assert cot.pick == (words, to_model_box(Box(*object_box(camera, layout.named(target), poses[target])), SIZE))
        assert sample.regions[sample.picked][1] == cot.pick[1]
        assert sample.wrist is not None and sample.wrist.shape == sample.primary.shape == (SIZE[1], SIZE[0], 3)
        state = data.space.normalize(demo.states[frame : frame + 1])[0]
        state[6] = np.clip(state[6], -1.0, 1.0)  # the gripper channel, as the handler clips it
        assert np.allclose(sample.proprio[:7], state, atol=1e-5)  # the fingers as they stopped on the object
        chunk = data.trajectory(data.episodes[e], frame)[1:]
        assert np.array_equal(sample.action, chunk) and np.array_equal(data.episodes[e].states, demo.targets)
        guidance = demo.draw.guidance
        if guidance.pick is not None:  # the box the operator drew is the target's, at the start
            start = primary_box(CONFIG, layout, target)
            assert abs(guidance.pick.x1 - start.x1) <= 1 and abs(guidance.pick.y2 - start.y2) <= 1
        assert data.instruction(i) == demo.draw.instruction
        checked.add(e)
    assert len(checked) > EPISODES / 2
    lifted = [i for i, (e, k) in enumerate(data.index) if k > len(data.demos[e].states) - 110][:3]
    for i in lifted:  # late in the lift the object has moved up with the gripper
        e, frame = data.index[i]
        start = to_model_box(primary_box(CONFIG, data.demos[e].draw.layout, data.demos[e].draw.target), SIZE)
        assert parse_cot(data.sample(i).cot_text).pick[1][1] < start[1]


def test_the_command_trains_on_rendered_demonstrations_from_a_pretrained_reasoner_and_its_probe(tmp_path: Path) -> None:
    runner = CliRunner()
    pre = tmp_path / "pre"
    ok = runner.invoke(app, ["train", "--layouts", "20", "-o", str(pre), "--steps", "2", "--batch-size", "2",
                             "--resize-short-side", "128", "--threads", "1"])
    assert ok.exit_code == 0, ok.output
    out = tmp_path / "demos"
    ok = runner.invoke(app, ["train", "--sim-demos", "3", "-o", str(out), "--steps", "2", "--batch-size", "2",
                             "--lr", "1e-12", "--resize-short-side", "128", "--threads", "1",
                             "--init", str(pre / "ckpt-2")])
    assert ok.exit_code == 0, ok.output
    assert "episode(s), cpu" in ok.output and "training on" in ok.output
    record = json.loads((out / "train.json").read_text())
    assert record["data"] == ["demonstrations of the simulated cell's expert, rendered: 3 from seed 2000000"]
    history = [json.loads(line) for line in (out / "losses.jsonl").read_text().splitlines()]
    assert all(h["action_loss"] > 0 and h["cot_loss"] > 0 and h["patch_loss"] > 0 for h in history)
    load_checkpoint(out / "ckpt-2", out / "base-model")  # strictly, as run and eval load it
    probes = [torch.load(run / "ckpt-2" / STATE_FILE, weights_only=False)[PATCH_TRUTH_STATE] for run in (pre, out)]
    assert all(torch.allclose(probes[0][k], probes[1][k], atol=1e-6) for k in probes[0])  # carried over by --init
    refused = runner.invoke(app, ["train", "--sim-demos", "0", "-o", str(tmp_path / "zero")])
    assert refused.exit_code == 2 and "--sim-demos" in refused.output
    refused = runner.invoke(app, ["train", "--sim-demos", "2", "--layouts", "2", "-o", str(tmp_path / "both")])
    assert refused.exit_code == 2 and "one of the three" in refused.output
    assert not (tmp_path / "zero").exists() and not (tmp_path / "both").exists()


def test_scheduled_sampling_feeds_the_head_the_thought_the_reasoner_writes_at_run_time(data: SimDemoData,
                                                                                       tiny_checkpoint) -> None:
    loaded = load_checkpoint(*tiny_checkpoint)
    sample, instruction = data.sample(5), data.instruction(5)
    encoded = encode(loaded, sample, instruction)
    objective = Objective(loaded, decoded_share=1.0)
    objective.cot_max_length = 12
    decoded = objective.decoded(encoded, objective.primary_features(encoded.primary))
    start = int((encoded.labels[0] != IGNORE).nonzero()[0])
    assert torch.equal(decoded.input_ids[0, : start + 1], encoded.input_ids[0, : start + 1])  # the same prompt
    assert (decoded.labels == IGNORE).all() and decoded.regions == () and decoded.picked is None
    run_time = load_checkpoint(*tiny_checkpoint)  # the run's reasoner, on a model of its own (its attention)
    reasoner = Reasoner(run_time.vlm, run_time.tokenizer, run_time.image_preprocessor,
                        cot_max_length=run_time.cot_max_length, layers=run_time.feature_layers)
    prompt = build_prompt(instruction, run_time.image_preprocessor.num_tokens(run_time.image_preprocessor(sample.primary)))
    thought = reasoner.think(sample.primary, prompt, decode_tokens=12)
    written = decoded.input_ids[0, start + 1 :].tolist()
    assert written == list(thought.token_ids[1 : 1 + len(written)])
    assert len(written) == 12 or written[-1] == objective.cot_end_id  # the whole budget, or up to <|cot_end|>

    batch = [encode(loaded, data.sample(i), data.instruction(i)) for i in (5, 9)]
    forced = Objective(loaded)(batch, torch.Generator().manual_seed(0))
    sampled = objective(batch, torch.Generator().manual_seed(0))
    assert torch.allclose(sampled["cot_loss"], forced["cot_loss"], atol=1e-6)  # the CoT still learns the truth
    assert not torch.allclose(sampled["action_loss"], forced["action_loss"])  # the head read another thought
    sampled["action_loss"].backward()
    assert loaded.vlm.model.language_model.layers[-1].mlp.down_proj.weight.grad.abs().sum() > 0
