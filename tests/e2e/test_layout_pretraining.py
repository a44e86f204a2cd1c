"""`gta-app train --layouts N`: rendered layouts as CoT-only samples whose guidance and chain
of thought agree on the target, named by what the image shows; the reasoner alone trains."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from gta_app.cli import app
from gta_app.config import load_config
from gta_app.policy.checkpoint import load_checkpoint
from gta_app.policy.cot import model_to_pixels, parse_cot
from gta_app.policy.prompt import to_model_box
from gta_app.scene import look_alike_name
from gta_app.scene_guidance import primary_box
from gta_app.training.layouts import GUIDED_TWIN, LayoutData
from gta_app.training.data import TrainingData
from gta_app.training.loop import (NUM_ACTIONS, PATCH_TRUTH_STATE, STATE_FILE, TrainError, TrainSettings,
                                   sine_position_table, train)
from gta_app.training.objective import Objective, encode
from gta_app.training.patch_truth import PatchTruth
from gta_core.messages import CoT

CONFIG = load_config()
SIZE = (CONFIG.cameras["primary"].width, CONFIG.cameras["primary"].height)
DRAWS = 240


@pytest.fixture(scope="module")
def data() -> LayoutData:
    return LayoutData(CONFIG, 5000, NUM_ACTIONS, resize_short_side=128)


def _inside(point: tuple[float, float], box) -> bool:
    return box.x1 <= point[0] <= box.x2 and box.y1 <= point[1] <= box.y2


def test_guidance_and_the_chain_of_thought_agree_on_the_target(data: LayoutData) -> None:
    twin_targets = guided_twins = 0
    for i in range(DRAWS):
        drawn = data.draw(i)
        layout, target = drawn.layout, drawn.target
        cot = parse_cot(data.sample(i).cot_text) if i < 40 else drawn.cot
        # Only the pick box and the affordance point; the pick named as the image shows it.
        assert cot == CoT(pick=cot.pick, affordance=cot.affordance) and cot.pick and cot.affordance
        assert cot.pick[0] == look_alike_name(CONFIG.scene.objects, target) and "second" not in drawn.task + cot.pick[0]
        truth = primary_box(CONFIG, layout, target)
        assert cot.pick[1] == to_model_box(truth, SIZE)
        assert _inside(model_to_pixels(cot.affordance, SIZE), truth)
        twins = [n for n in layout.names if look_alike_name(CONFIG.scene.objects, n) == cot.pick[0]]
        g = drawn.guidance
        if len(twins) > 1:
            twin_targets += 1
            guided_twins += g != type(g)()
            if g == type(g)():  # unguided look-alikes: the one furthest left, which the image can tell
                assert target == min(twins, key=lambda n: primary_box(CONFIG, layout, n).x1 + primary_box(CONFIG, layout, n).x2)
        if g.pick is not None:
            assert abs(g.pick.x1 - truth.x1) <= 1 and abs(g.pick.y2 - truth.y2) <= 1
        if g.point is not None:
            assert _inside((g.point.x, g.point.y), truth)
        if g.trace is not None:
            assert _inside(g.trace.points[-1], truth)  # the path ends on the object it goes for
    assert twin_targets > DRAWS / 5
    assert abs(guided_twins / twin_targets - GUIDED_TWIN) < 0.1


def test_every_sample_carries_where_each_kind_of_object_stands(data: LayoutData) -> None:
    assert data.kinds == ("blue cup", "green block", "red cup", "yellow block")  # the setup's, by look
    for i in range(12):
        drawn, sample = data.draw(i), data.sample(i)
        expected = {(data.kinds.index(look_alike_name(CONFIG.scene.objects, n)),
                     to_model_box(primary_box(CONFIG, drawn.layout, n), SIZE)) for n in drawn.layout.names}
        assert set(sample.regions) == expected and len(sample.regions) == len(drawn.layout.names)
        assert sample.regions[sample.picked][1] == parse_cot(sample.cot_text).pick[1]  # the CoT's pick


def test_the_patch_truth_term_trains_the_vision_tower_and_resumes_with_the_run(data: LayoutData, tmp_path: Path) -> None:
    settings = TrainSettings(steps=4, batch_size=2, save_every=2, seed=3)
    whole = train(data, tmp_path / "whole", settings, resize_short_side=128)
    history = [json.loads(line) for line in (tmp_path / "whole" / "losses.jsonl").read_text().splitlines()]
    assert all(0 < h["patch_loss"] < 1 and 0 < h["grounding_loss"] for h in history)
    assert all(h["loss"] == pytest.approx(h["cot_loss"] + h["patch_loss"] + h["grounding_loss"]) for h in history)

    def crash(progress) -> None:
        if progress.step == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(data, tmp_path / "cut", settings, resize_short_side=128, on_step=crash)
    cut = train(data, tmp_path / "cut", settings, resize_short_side=128)
    weights = [load_file(str(path / "model.safetensors")) for path in (whole, cut)]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    probes = [torch.load(path / STATE_FILE, weights_only=False)[PATCH_TRUTH_STATE] for path in (whole, cut)]
    assert all(torch.equal(probes[0][k], probes[1][k]) for k in probes[0])
    assert not any(k.startswith("truth") or "probe" in k for k in weights[0])  # the policy never runs it
    state = torch.load(whole / STATE_FILE, weights_only=False)  # a checkpoint of a run without the probe
    del state[PATCH_TRUTH_STATE]
    torch.save(state, whole / STATE_FILE)
    with pytest.raises(TrainError, match="has no patch-truth probe to resume"):
        train(data, tmp_path / "whole", replace(settings, steps=6), resize_short_side=128)


def test_the_probe_and_the_grounding_term_train_only_where_the_sample_knows_the_truth(data: LayoutData,
                                                                                   tiny_checkpoint) -> None:
    loaded = load_checkpoint(*tiny_checkpoint)
    vision = loaded.vlm.config.vision_config
    truth = PatchTruth(vision.out_hidden_size, len(data.kinds), vision.spatial_merge_size)
    batch = [encode(loaded, data.sample(i), data.instruction(i)) for i in range(2)]
    plain = Objective(loaded)(batch, torch.Generator().manual_seed(0))
    assert "patch_loss" not in plain and "grounding_loss" not in plain
    losses = Objective(loaded, truth=truth)(batch, torch.Generator().manual_seed(0))
    assert torch.allclose(losses["cot_loss"], plain["cot_loss"], atol=1e-6)  # eager attention, the same model
    assert losses["patch_loss"] > 0 and losses["grounding_loss"] > 0
    assert losses["loss"] == losses["cot_loss"] + losses["patch_loss"] + losses["grounding_loss"]
    losses["patch_loss"].backward(retain_graph=True)
    assert truth.probe.weight.grad.abs().sum() > 0
    assert loaded.vlm.model.visual.patch_embed.proj.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in loaded.vlm.model.language_model.parameters())  # the probe's term is the tower's
    losses["grounding_loss"].backward()
    layers = loaded.vlm.model.language_model.layers
    assert all(layer.self_attn.q_proj.weight.grad.abs().sum() > 0 for layer in layers[1:])
    unknown = [replace(e, regions=(), picked=None) for e in batch]
    none = Objective(loaded, truth=truth)(unknown, torch.Generator().manual_seed(0))
    assert none["patch_loss"] == 0 and none["grounding_loss"] == 0


def test_samples_are_the_same_on_every_draw(data: LayoutData) -> None:
    again = LayoutData(CONFIG, 5000, NUM_ACTIONS)
    for i in (0, 7, 4999):
        a, b = data.sample(i), again.sample(i)
        assert a.cot_text == b.cot_text and data.instruction(i) == again.instruction(i)
        assert np.array_equal(a.primary, b.primary) and a.wrist is None
    assert data.sample(1).cot_text != data.sample(2).cot_text


def test_a_cot_only_sample_trains_the_reasoner_alone(data: LayoutData, tiny_checkpoint) -> None:
    loaded = load_checkpoint(*tiny_checkpoint)
    batch = [encode(loaded, data.sample(i), data.instruction(i)) for i in range(2)]
    assert all(e.wrist is None for e in batch)
    losses = Objective(loaded)(batch, torch.Generator().manual_seed(0))
    assert losses["action_loss"] == 0 and losses["cot_loss"] > 0
    losses["loss"].backward()
    assert all(p.grad is None for p in loaded.head.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in loaded.vlm.parameters())


def test_the_command_pretrains_and_refuses_mixed_data(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "pretrain"
    ok = runner.invoke(app, ["train", "--layouts", "50", "-o", str(out), "--steps", "2", "--batch-size", "2",
                             "--resize-short-side", "128", "--threads", "1"])
    assert ok.exit_code == 0, ok.output
    assert "training on 50 rendered layouts (the reasoner alone, CoT only)" in ok.output
    config = json.loads((out / "ckpt-2" / "config.json").read_text())
    assert config["use_cot_training"] is True and config["resize_short_side"] == 128
    record = json.loads((out / "train.json").read_text())
    assert record["data"] == ["layouts of the simulated cell: 50 from seed 1000000"]
    history = [json.loads(line) for line in (out / "losses.jsonl").read_text().splitlines()]
    assert [h["action_loss"] for h in history] == [0.0, 0.0]
    load_checkpoint(out / "ckpt-2", out / "base-model")  # strictly, as run and eval load it
    for args in (["train", "-o", str(tmp_path / "none")], ["train", str(tmp_path), "--layouts", "5", "-o", str(tmp_path / "both")]):
        refused = runner.invoke(app, args)
        assert refused.exit_code == 2 and "give DATA (exports or LeRobot datasets), --layouts N or --sim-demos N" in refused.output
    refused = runner.invoke(app, ["train", "--layouts", "0", "-o", str(tmp_path / "zero")])
    assert refused.exit_code == 2 and "--layouts" in refused.output
    assert not any((tmp_path / name).exists() for name in ("none", "both", "zero"))


def test_a_run_on_demonstrations_starts_from_the_pretrained_reasoner(sim_export: Path, tmp_path: Path) -> None:
    layouts = LayoutData(CONFIG, 20, NUM_ACTIONS, resize_short_side=128)
    pre = train(layouts, tmp_path / "pre", TrainSettings(steps=2, batch_size=2, save_every=2, seed=1), resize_short_side=128)
    demos = TrainingData([sim_export.parent], NUM_ACTIONS)
    settings = TrainSettings(steps=1, batch_size=1, lr=1e-12, warmup_steps=1, seed=2, init=str(pre))
    started = train(demos, tmp_path / "demos", settings, resize_short_side=128)
    fresh = train(demos, tmp_path / "fresh", replace(settings, init=None), resize_short_side=128)
    weights = {name: load_file(str(path / "model.safetensors")) for name, path in
               (("pre", pre), ("started", started), ("fresh", fresh))}
    assert weights["pre"].keys() == weights["started"].keys()
    assert all(torch.allclose(weights["pre"][k], weights["started"][k], atol=1e-6) for k in weights["pre"])
    assert not all(torch.allclose(weights["pre"][k], weights["fresh"][k], atol=1e-6) for k in weights["pre"])
    config = json.loads((started / "config.json").read_text())
    assert config["joint_norm_stats"]["q01"] == demos.joint_norm_stats["q01"]  # the demonstrations' own statistics
    with pytest.raises(TrainError, match="not a checkpoint of a `gta-app train` run"):
        train(demos, tmp_path / "nowhere", replace(settings, init=str(tmp_path / "nothing")), resize_short_side=128)
    other = tmp_path / "other-base"  # a run whose base model is another
    other.mkdir()
    (other / "ckpt-2").symlink_to(pre)
    shutil.copytree(tmp_path / "pre" / "base-model", other / "base-model")
    (other / "base-model" / "config.json").write_text("{}")
    with pytest.raises(TrainError, match="its run's base model differs"):
        train(demos, tmp_path / "refused", replace(settings, init=str(other / "ckpt-2")), resize_short_side=128)
    assert not (tmp_path / "nowhere").exists() and not (tmp_path / "refused").exists()


def test_the_vision_position_table_starts_readable(tmp_path: Path) -> None:
    table = torch.zeros(256, 32)
    sine_position_table(table)
    cells = torch.tensor([[r, c] for r in range(16) for c in range(16)], dtype=torch.float64)
    features = torch.cat([table.double(), torch.ones(256, 1, dtype=torch.float64)], dim=1)
    fit = torch.linalg.lstsq(features, cells).solution
    assert (features @ fit - cells).abs().max() < 1e-6  # every token's row and column, read linearly
    assert len({tuple(row.tolist()) for row in table}) == 256 and table.abs().max() <= 0.3 + 1e-6
    with pytest.raises(TrainError, match="not a square grid"):
        sine_position_table(torch.zeros(250, 32))
    # A new run starts with it (and its first checkpoint keeps it until training moves it).
    out = train(LayoutData(CONFIG, 4, NUM_ACTIONS, resize_short_side=128), tmp_path / "run",
                TrainSettings(steps=1, batch_size=1, lr=1e-12, warmup_steps=1), resize_short_side=128)
    written = load_file(str(out / "model.safetensors"))["vlm.model.visual.pos_embed.weight"]
    assert torch.allclose(written, table, atol=1e-6)
