"""What the commands make of their inputs: --set reaches every key it accepts, and a bad
device, file or value is one line and a documented exit code, never a traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from gta_app import cli
from gta_app.config import load_config
from gta_app.runtime import session

APP = [sys.executable, "-m", "gta_app"]


def run_app(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*APP, "run", *args], stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ, PYTHONUNBUFFERED="1"))


class SessionSpy:
    """Stands in for the episode: keeps the setup and options `run` built, runs nothing."""

    seen: list[tuple] = []

    def __init__(self, config, options) -> None:
        SessionSpy.seen.append((config, options))

    def run(self) -> int:
        return 0


@pytest.fixture
def built(monkeypatch):
    SessionSpy.seen = []
    monkeypatch.setattr(session, "Session", SessionSpy)

    def invoke(*args: str):
        result = CliRunner().invoke(cli.app, ["run", "--task", "pick the red cup", "--sim", "--no-record", *args])
        assert result.exit_code == 0, result.output
        return SessionSpy.seen[-1]

    return invoke


@pytest.mark.parametrize(
    ("override", "read"),
    [
        ("policy.seed=7", lambda config, options: (config.policy.seed, options.seed) == (7, 7)),
        ("policy.checkpoint='/ckpt/ckpt-9'", lambda config, options: config.policy.checkpoint == Path("/ckpt/ckpt-9")),
        ("policy.base_model='/models/qwen'", lambda config, options: config.policy.base_model == Path("/models/qwen")),
        ("policy.reasoner_device='cuda:1'", lambda config, options: config.policy.reasoner_device == "cuda:1"),
        ("policy.actor_device='cuda:1'", lambda config, options: config.policy.actor_device == "cuda:1"),
    ],
)
def test_set_reaches_the_keys_that_also_have_flags(built, override, read):
    config, options = built("--set", override)
    assert read(config, options)


def test_a_flag_given_wins_over_set_and_one_not_given_keeps_it(built):
    config, options = built("--seed", "3", "--set", "policy.seed=7", "--set", "policy.actor_device='cuda:0'")
    assert (config.policy.seed, options.seed, config.policy.actor_device) == (3, 3, "cuda:0")


def test_set_checkpoint_is_loaded_not_ignored(tmp_path):
    path = tmp_path / "never.mcap"
    result = run_app("--task", "pick the red cup", "--sim", "--set", f"policy.checkpoint='{tmp_path / 'absent'}'",
                     "--set", f"policy.base_model='{tmp_path}'", "--record", str(path))
    assert result.returncode == 2, result.stderr
    assert f"checkpoint directory {tmp_path / 'absent'} does not exist" in result.stderr
    assert "Traceback" not in result.stderr
    assert not path.exists()


@pytest.mark.parametrize("override", ["watchdog.feedback_s=1e9", "limits.max_step_rad=[0.01, 0.01, nan, 0.01, 0.01, 0.01]"])
def test_set_that_switches_a_protection_off_is_refused_before_anything_starts(override):
    result = CliRunner().invoke(cli.app, ["run", "--task", "pick the red cup", "--sim", "--no-record", "--set", override])
    assert result.exit_code == 2
    assert result.output.startswith(f"error: --set {override.split('=')[0]}")
    assert len(result.output.strip().splitlines()) == 1


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a torch that cannot reach a GPU")
@pytest.mark.parametrize("flag", ["--reasoner-device", "--actor-device"])
def test_a_cuda_device_on_a_cpu_only_torch_is_a_usage_error(tmp_path, flag):
    path = tmp_path / "never.mcap"
    result = run_app("--task", "pick the red cup", "--sim", "--tiny", flag, "cuda:0", "--record", str(path))
    assert result.returncode == 2, result.stderr
    assert "error: device cuda:0 is not available: this torch was built without CUDA" in result.stderr
    assert "Traceback" not in result.stderr
    assert not path.exists()


def foreign_mcap(path: Path) -> None:
    """A valid MCAP file some other program wrote: one JSON channel, one message."""
    from mcap.writer import Writer

    with path.open("wb") as f:
        writer = Writer(f)
        writer.start(library="someone else")
        channel = writer.register_channel("/chatter", "json", 0)
        writer.add_message(channel, 1, b'{"text": "hello"}', 1)
        writer.finish()


def empty_episode(path: Path) -> None:
    from gta_app.recording.writer import Recorder

    Recorder(path, {"task": "pick the red cup"}).close()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda path: path.write_bytes(os.urandom(4096)), "is not an MCAP file"),
        (foreign_mcap, "has no 'episode' metadata: not a gta-app recording"),
        (empty_episode, "has no messages on /camera/primary/image: nothing to replay"),
    ],
)
def test_a_file_that_cannot_be_replayed_is_one_error_and_records_nothing(tmp_path, make, message):
    source, path = tmp_path / "source.mcap", tmp_path / "never.mcap"
    make(source)
    result = run_app("--task", "pick the red cup", "--replay", str(source), "--record", str(path))
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith(f"error: --replay: {source}") and message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert "Traceback" not in result.stderr
    assert not path.exists()


def test_a_viewer_file_in_a_missing_folder_is_a_usage_error(tmp_path):
    path = tmp_path / "never.mcap"
    result = run_app("--task", "pick the red cup", "--sim", "--tiny", "--viewer", str(tmp_path / "absent" / "view.rrd"),
                     "--record", str(path))
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip() == f"error: viewer: cannot write {tmp_path / 'absent' / 'view.rrd'}: folder {tmp_path / 'absent'} does not exist"
    assert not path.exists()


def test_record_into_a_file_instead_of_a_folder_is_a_usage_error(tmp_path):
    target = tmp_path / "a-file"
    target.write_text("keep me")
    result = CliRunner().invoke(cli.app, ["record", "--sim", "--task", "pick up the red cup", "--output-dir", str(target)])
    assert result.exit_code == 2
    assert result.output.strip() == f"error: --output-dir {target} is a file, not a folder"
    assert target.read_text() == "keep me"


@pytest.mark.parametrize("variant", ["2deg", "legacy"])
def test_ee6d_chunks_are_solved_with_the_arms_kinematics_variant(variant):
    from drivers.piper.kinematics import flange_pose

    config = load_config(None, {"arm.fk_variant": variant})
    q = np.array([0.2, 1.0, -0.9, 0.1, 0.5, -0.3])
    solved = session.actor_ik(config)(flange_pose(q, variant), q + 0.05)
    assert solved is not None
    np.testing.assert_allclose(flange_pose(solved, variant)[:3, 3], flange_pose(q, variant)[:3, 3], atol=2e-4)
    other = "legacy" if variant == "2deg" else "2deg"
    assert np.abs(flange_pose(solved, other)[:3, 3] - flange_pose(q, variant)[:3, 3]).max() > 1e-3


def test_the_dtype_reaches_the_built_in_model_too():
    config = load_config(None, {"policy.dtype": "bfloat16"})
    policy = session.load_policy(config, 0, lambda text: None)
    assert {p.dtype for p in policy.head.parameters()} == {torch.bfloat16}
