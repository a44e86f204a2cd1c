"""What `run` and `record` accept on the command line: an empty task, a place box without its
phrase and a task the model cannot take are refused with one line and exit code 2, before
anything is recorded."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from gta_app.cli import app


def invoke(*args: str):
    return CliRunner().invoke(app, list(args))


@pytest.mark.parametrize("command", ["run", "record"])
@pytest.mark.parametrize("task", ["", "   ", "\t"])
def test_an_empty_task_is_refused_with_one_line_and_exit_2(tmp_path: Path, command: str, task: str) -> None:
    where = ["--record", str(tmp_path / "x.mcap")] if command == "run" else ["--output-dir", str(tmp_path / "o")]
    result = invoke(command, "--sim", "--task", task, *where)
    assert result.exit_code == 2, result.output
    assert result.output == 'error: --task is empty: say what the robot should do, e.g. --task "pick the red cup"\n'
    assert not any(tmp_path.iterdir())


def test_a_place_box_without_its_phrase_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    result = invoke("run", "--sim", "--task", "put the red cup in the bowl", "--place-box", "400,300,500,400",
                    "--record", str(path))
    assert result.exit_code == 2
    assert result.output.startswith("error: --place-box needs --place PHRASE") and result.output.count("\n") == 1
    result = invoke("run", "--sim", "--task", "put the red cup in the bowl", "--place-box", "400,300,500,400",
                    "--place", "tray", "--record", str(path))
    assert result.exit_code == 2
    assert result.output.startswith("error: the place box's phrase 'tray' is not in the task")
    assert not path.exists()


def test_a_task_over_the_models_token_limit_is_refused_before_recording(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    task = "pick the red cup " * 100  # 1700 bytes: one token each for the tiny model's byte-level tokenizer
    result = invoke("run", "--sim", "--tiny", "--task", task, "--record", str(path))
    assert result.exit_code == 2, result.output
    assert ("error: --task: the instruction would be 1699 tokens; this model takes at most 1438 (one thought has "
            "1536 tokens of context: 74 for the image and the prompt frame, 24 for the chain of thought)") in result.output
    assert not path.exists()
