"""The shipped simulated-cell checkpoint: it loads strictly, `run` on the simulated cell uses it
when no checkpoint is given (and the tiny model only when asked), and two `eval` episodes of
it run end to end and write their JSON. No success rate is asserted here: bench/README.md
has the measured figures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from sim_poses import ArmStub
from typer.testing import CliRunner

from drivers.piper.kinematics import PiperModel
from drivers.sim.scene import SimScene
from gta_app.cli import app
from gta_app.config import load_config
from gta_app.guidance import apply, parse_line
from gta_app.policy.checkpoint import load_checkpoint
from gta_app.policy.policy import Policy
from gta_app.policy.prompt import directive
from gta_app.recording.reader import open_recording
from gta_app.scene import camera_models, scene_objects, table_height_m
from gta_app.sim_policy import BASE_MODEL, CHECKPOINT, with_sim_policy, without_checkpoint
from gta_core.messages import Frame, Guidance
from gta_core.names import PRIMARY

APP = [sys.executable, "-m", "gta_app"]


def run_app(*args: str, timeout: float = 180.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*APP, *args], stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, PYTHONUNBUFFERED="1"))


def test_the_shipped_checkpoint_loads_strictly_as_trained() -> None:
    loaded = load_checkpoint(CHECKPOINT, BASE_MODEL)
    state = json.loads((CHECKPOINT / "state.json").read_text())
    assert state["global_step"] > 0 and loaded.checkpoint_id.startswith("sim-cell-policy@")
    assert loaded.config["resize_short_side"] == 256 and loaded.action_space.name == "joint"


def test_the_simulated_cell_defaults_to_it_and_a_given_checkpoint_or_tiny_wins() -> None:
    config = load_config()
    assert config.policy.checkpoint is None
    shipped = with_sim_policy(config)
    assert (shipped.policy.checkpoint, shipped.policy.base_model) == (CHECKPOINT, BASE_MODEL)
    given = config.model_copy(update={"policy": config.policy.model_copy(update={"checkpoint": Path("/mine")})})
    assert with_sim_policy(given).policy.checkpoint == Path("/mine")
    base = config.model_copy(update={"policy": config.policy.model_copy(update={"base_model": Path("/qwen")})})
    assert (with_sim_policy(base).policy.checkpoint, with_sim_policy(base).policy.base_model) == (None, Path("/qwen"))
    assert without_checkpoint(shipped).policy.checkpoint is None


def test_a_steering_change_s_first_thought_drafts_from_the_last_one_and_thinks_the_same() -> None:
    """The thought the operator waits for after typing guidance: checked against the last CoT it
    is the same thought in fewer passes. The shipped checkpoint's CoT is the pick box and the
    affordance point, so a new box rewrites most of its digits, not its tags and words."""
    torch.set_num_threads(1)
    config = load_config()
    scene = SimScene(scene_objects(config), table_height_m(config), arm_state=ArmStub())
    model = camera_models(config)[PRIMARY]
    frame = Frame(PRIMARY, 1, 1, scene.render(model))
    size = (model.intrinsics.width, model.intrinsics.height)
    drafted = Policy.load(CHECKPOINT, BASE_MODEL, arm=PiperModel())
    plain = Policy.load(CHECKPOINT, BASE_MODEL, arm=PiperModel(), speculative=False)
    drafted.reason(frame, directive("pick the red cup", Guidance(), frame.size), version=1)
    box = apply(parse_line("b 200 150 300 250 red cup", size), Guidance())
    fast = drafted.reason(frame, directive("pick the red cup", box, frame.size, 1), version=2)
    slow = plain.reason(frame, directive("pick the red cup", box, frame.size, 1), version=2)
    assert fast.cot_text == slow.cot_text
    torch.testing.assert_close(fast.features, slow.features, rtol=1e-5, atol=1e-4)
    assert slow.timings["forward_passes"] == slow.timings["tokens"] - 2  # one per token fed
    assert fast.timings["forward_passes"] < 0.75 * slow.timings["forward_passes"], fast.timings


def test_run_on_the_simulated_cell_records_the_shipped_checkpoint(tmp_path: Path) -> None:
    path = tmp_path / "episode.mcap"
    result = run_app("run", "--task", "pick the red cup", "--sim", "--duration", "6", "--record", str(path))
    assert result.returncode == 0, result.stderr
    assert "MEANINGLESS" not in result.stdout and "[policy] checkpoint sim-cell-policy@" in result.stdout
    with open_recording(path) as recording:
        assert recording.metadata["checkpoint_id"] == load_checkpoint(CHECKPOINT, BASE_MODEL).checkpoint_id
        first = next(recording.messages("/policy/reasoning")).data["timings"]
    # Checked against the reasoner's unpublished thought about the first frame, not decoded token by token.
    assert first["forward_passes"] < first["tokens"] / 3, first


def test_tiny_and_a_checkpoint_exclude_each_other(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["run", "--task", "pick the red cup", "--sim", "--tiny", "--checkpoint",
                                      str(tmp_path), "--record", str(tmp_path / "x.mcap")])
    assert result.exit_code == 2 and result.output == "error: --tiny and --checkpoint exclude each other\n"
    assert not (tmp_path / "x.mcap").exists()


def test_two_eval_episodes_of_the_shipped_checkpoint_write_their_json(tmp_path: Path) -> None:
    out, report = tmp_path / "eval", tmp_path / "eval.json"
    result = run_app("eval", "--episodes", "2", "--seed", "7", "--duration", "4", "-o", str(out),
                     "--json", str(report), timeout=300.0)
    assert result.returncode == 0, result.stderr
    document = json.loads(report.read_text())
    assert document["scenario"] == "default" and document["policy"] == "checkpoint"
    assert [e["seed"] for e in document["episodes"]] == [7, 8]
    for episode in document["episodes"]:
        assert isinstance(episode["success"], bool) and episode["target"] == "red cup"
        with open_recording(Path(episode["recording"])) as recording:
            assert recording.metadata["checkpoint_id"].startswith("sim-cell-policy@")
    assert (out / "checkpoint-contact-sheet.png").stat().st_size > 10_000
