"""`gta-app eval`: the interval, the judge on scripted scene states, the scenarios' targets and
guidance, and whole-app episodes end to end (the tiny model writes its JSON; the scripted
expert succeeds, which shows the harness sees success). No success rate is asserted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from sim_poses import grasp_q
from typer.testing import CliRunner

from drivers.piper.kinematics import link_frames
from drivers.sim.scene import SceneState
from gta_app.cli import app
from gta_app.config import ConfigError, load_config
from gta_app.eval.judge import HOLD_S, SuccessJudge
from gta_app.eval.scenarios import episode_spec
from gta_app.eval.stats import wilson_interval
from gta_app.guidance import SetPick, parse_line
from gta_app.recording.reader import open_recording
from gta_app.scene import camera_models

CONFIG = load_config()
PRIMARY = camera_models(CONFIG)["primary"]
APP = [sys.executable, "-m", "gta_app", "eval"]


@pytest.mark.parametrize(
    ("successes", "episodes", "low", "high"),
    [(0, 10, 0.0, 0.2775), (5, 10, 0.2366, 0.7634), (8, 10, 0.4902, 0.9433), (10, 10, 0.7225, 1.0),
     (1, 1, 0.2065, 1.0)],
)
def test_the_wilson_interval_matches_known_values(successes: int, episodes: int, low: float, high: float) -> None:
    assert wilson_interval(successes, episodes) == pytest.approx((low, high), abs=5e-5)


def test_the_wilson_interval_refuses_impossible_counts() -> None:
    for successes, episodes in ((1, 0), (3, 2), (-1, 4)):
        with pytest.raises(ValueError, match="0 <= successes <= episodes"):
            wilson_interval(successes, episodes)


def state(held: str | None, lift_m: float) -> SceneState:
    pose = np.eye(4)
    pose[2, 3] = lift_m
    q = grasp_q(0.3, 0.0, 0.1)
    return SceneState(q, 0.05, tuple(link_frames(q)), {"red cup": pose, "blue cup": pose}, held, {})


def test_the_judge_wants_the_target_lifted_and_held() -> None:
    judge = SuccessJudge({"red cup"}, 0.0)
    assert judge.observe(0.0, state(None, 0.0)) is None
    assert judge.observe(0.1, state("red cup", 0.03)) is None  # held, not yet high enough
    assert judge.observe(0.2, state("red cup", 0.06)) is None  # high enough since 0.2 s
    assert judge.observe(0.2 + HOLD_S / 2, state("red cup", 0.08)) is None
    assert judge.observe(0.3 + HOLD_S / 2, state(None, 0.0)) is None  # dropped: the streak is over
    assert judge.observe(1.0, state("red cup", 0.07)) is None
    verdict = judge.observe(1.0 + HOLD_S, state("red cup", 0.07))
    assert verdict is not None and verdict.success and verdict.lifted == "red cup" and verdict.time_s == 1.0


def test_the_judge_fails_an_episode_that_lifts_another_object() -> None:
    judge = SuccessJudge({"red cup"}, 0.0)
    assert judge.observe(0.0, state("blue cup", 0.06)) is None
    verdict = judge.observe(HOLD_S, state("blue cup", 0.06))
    assert verdict is not None and not verdict.success and verdict.reason == "wrong object: lifted blue cup"


def test_the_default_scenario_counts_every_red_cup_of_the_layout() -> None:
    for seed in range(10):
        spec = episode_spec(CONFIG, "default", seed)
        assert spec.task == "pick the red cup" and spec.intended == "red cup"
        red = {o.name for o in spec.layout.objects if o.color_rgb == (200, 30, 30)}
        assert spec.targets == red and "red cup" in red


def test_pick_each_names_one_present_object_by_its_looks_and_only_it_or_its_look_alike_counts() -> None:
    intended, named = set(), set()
    for seed in range(30):
        spec = episode_spec(CONFIG, "pick-each", seed)
        assert spec.intended in spec.layout.names
        if spec.intended == "second red cup":  # no image tells it from the red cup: named and counted alike
            assert spec.task == "pick the red cup" and spec.targets == {"red cup", "second red cup"}
        else:
            assert spec.task == f"pick the {spec.intended}"
            look_alikes = {"red cup", "second red cup"} if spec.intended == "red cup" else {spec.intended}
            assert spec.targets == look_alikes & set(spec.layout.names)
        intended.add(spec.intended)
        named.add(spec.task)
    assert len(intended) >= 4 and "second red cup" in intended and not any("second" in task for task in named)


def test_two_red_cups_guidance_goes_on_the_intended_cup() -> None:
    intended = set()
    for seed in range(8):
        spec = episode_spec(CONFIG, "two-red-cups", seed, "box")
        assert {"red cup", "second red cup"} <= set(spec.layout.names) and spec.targets == {spec.intended}
        intended.add(spec.intended)
        box = spec.guidance.pick
        assert box is not None and box.phrase == "red cup" and spec.guidance_flags.startswith("--box ")
        for name in ("red cup", "second red cup"):
            obj = spec.layout.named(name)
            u, v = PRIMARY.project(np.array([[*obj.position_m, obj.height_m / 2]]))[0]
            inside = box.x1 <= u <= box.x2 and box.y1 <= v <= box.y2
            assert inside == (name == spec.intended), (seed, name)
        point = episode_spec(CONFIG, "two-red-cups", seed, "point").guidance.point
        assert box.x1 <= point.x <= box.x2 and box.y1 <= point.y <= box.y2
        trace = episode_spec(CONFIG, "two-red-cups", seed, "trace").guidance.trace
        assert len(trace.points) == 5 and np.hypot(trace.points[-1][0] - point.x, trace.points[-1][1] - point.y) < 2
        typed = episode_spec(CONFIG, "two-red-cups", seed, "typed-box")
        assert typed.guidance.empty
        command = parse_line(typed.typed_line, (640, 480))
        assert isinstance(command, SetPick) and command.box.phrase == "red cup"
        assert command.box.x1 == pytest.approx(box.x1, abs=0.5) and command.box.y2 == pytest.approx(box.y2, abs=0.5)
    assert intended == {"red cup", "second red cup"}


def test_unknown_scenarios_and_guidance_are_refused_by_name() -> None:
    with pytest.raises(ConfigError, match="unknown scenario 'juggle'; scenarios: default, pick-each, two-red-cups"):
        episode_spec(CONFIG, "juggle", 0)
    with pytest.raises(ConfigError, match="unknown guidance 'wave'"):
        episode_spec(CONFIG, "default", 0, "wave")


def run_eval(*args: str, timeout: float = 150.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*APP, *args], stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, PYTHONUNBUFFERED="1"))


def test_bad_eval_options_are_one_line_usage_errors(tmp_path: Path) -> None:
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "x").write_text("")
    cases = [
        (["--scenario", "juggle"], "error: --scenario 'juggle': scenarios are default, pick-each, two-red-cups"),
        (["--guidance", "wave"], "error: --guidance 'wave': use one of none, box, point, trace, typed-box"),
        (["--policy", "oracle", "-o", str(tmp_path / "b")], "error: unknown policy 'oracle'; policies: checkpoint, tiny, expert"),
        (["-o", str(tmp_path / "taken")], f"error: --output-dir {tmp_path / 'taken'} is not an empty folder"),
        (["--checkpoint", str(tmp_path / "none"), "--base-model", str(tmp_path / "none"), "-o", str(tmp_path / "c")],
         "error: "),
    ]
    for args, message in cases:
        result = CliRunner().invoke(app, ["eval", *args])
        assert result.exit_code == 2, (args, result.output)
        assert result.output.strip().splitlines() == [result.output.strip()] and result.output.startswith(message)
    assert not (tmp_path / "b").exists()


def command_stream(path: Path) -> list[tuple[int, bytes]]:
    """Every `/robot/command` message of a recording: its log time and its bytes."""
    with path.open("rb") as f:
        return [(m.log_time, m.data) for _, _, m in make_reader(f).iter_messages(topics=["/robot/command"])]


def outcomes(document: dict) -> list[tuple]:
    return [(row["policy"], e["seed"], e["success"], e["reason"], e["time_to_success_s"], e["holds"],
             e["watchdog_trips"]) for row in document["rows"] for e in row["episodes"]]


@pytest.mark.timeout(600)
def test_simulated_time_gives_the_same_episodes_twice_even_beside_a_cpu_hog(tmp_path: Path) -> None:
    """The same seeds, policies and settings on simulated time: the same outcomes and times and
    byte-identical command streams, whether the machine is idle or both cores are busy, and
    whether the episodes run one after another or two processes at a time."""
    documents = []
    for run in ("quiet", "loaded"):
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2 if run == "loaded" else 0)]
        try:
            report = tmp_path / f"{run}.json"
            result = run_eval("--policy", "tiny", "--policy", "expert", "--episodes", "2", "--seed", "5",
                              "--duration", "6", "-o", str(tmp_path / run), "--json", str(report),
                              *(["--jobs", "2"] if run == "loaded" else []), timeout=300)
        finally:
            for hog in hogs:
                hog.kill()
                hog.wait()
        assert result.returncode == 0, result.stderr
        documents.append(json.loads(report.read_text()))
        # One line per finished episode, the time left estimated until the last one.
        progress = [line for line in result.stdout.splitlines() if line.startswith("[")]
        assert [line.split(" ")[0] for line in progress] == ["[1/4]", "[2/4]", "[3/4]", "[4/4]"], result.stdout
        assert "left" in progress[0] and "left" not in progress[-1] and "wall " in progress[-1]
    quiet, loaded = documents
    assert outcomes(quiet) == outcomes(loaded)
    assert [e["success"] for e in quiet["rows"][1]["episodes"]] == [True, True]  # the expert lifts: times compared
    assert quiet["timing"] == {"mode": "simulated", "latency": {"reasoner_s": 0.5, "actor_s": 0.1}}
    for row_quiet, row_loaded in zip(quiet["rows"], loaded["rows"], strict=True):
        for a, b in zip(row_quiet["episodes"], row_loaded["episodes"], strict=True):
            commands = command_stream(Path(a["recording"]))
            assert len(commands) > 600 and commands == command_stream(Path(b["recording"]))
            with open_recording(Path(a["recording"])) as recording:
                assert json.loads(recording.metadata["timing"])["mode"] == "simulated"


def test_two_tiny_model_episodes_run_end_to_end_and_write_their_json(tmp_path: Path) -> None:
    out, report = tmp_path / "eval", tmp_path / "eval.json"
    result = run_eval("--policy", "tiny", "--episodes", "2", "--seed", "5", "--duration", "3", "-o", str(out),
                      "--json", str(report), "--timing", "real")
    assert result.returncode == 0, result.stderr
    document = json.loads(report.read_text())
    assert document["scenario"] == "default" and document["policy"] == "tiny"
    assert [e["seed"] for e in document["episodes"]] == [5, 6]
    for episode in document["episodes"]:
        assert set(episode) >= {"seed", "success", "target", "time_to_success_s", "recording", "reason"}
        assert episode["target"] == "red cup" and isinstance(episode["success"], bool)
        assert episode["success"] or episode["reason"].split(":")[0] in ("timeout", "hold", "wrong object")
        with open_recording(Path(episode["recording"])) as recording:
            layout = json.loads(recording.metadata["layout"])
            assert layout["seed"] == episode["seed"] and recording.metadata["task"] == "pick the red cup"
    k = sum(e["success"] for e in document["episodes"])
    assert document["success_rate"] == k / 2 and document["ci95"] == pytest.approx(list(wilson_interval(k, 2)))
    assert (out / "tiny-contact-sheet.png").stat().st_size > 10_000
    assert "Wilson" in result.stdout and "│ tiny" in result.stdout


def test_the_expert_row_succeeds_with_a_box_typed_mid_episode(tmp_path: Path) -> None:
    report = tmp_path / "eval.json"
    result = run_eval("--scenario", "two-red-cups", "--guidance", "typed-box", "--typed-at", "1", "--policy", "expert",
                      "--episodes", "2", "--seed", "2", "--duration", "15", "-o", str(tmp_path / "eval"),
                      "--json", str(report))
    assert result.returncode == 0, result.stderr
    episodes = json.loads(report.read_text())["episodes"]
    assert [e["success"] for e in episodes] == [True, True], episodes
    for episode in episodes:
        assert episode["reason"] == f"lifted {episode['target']}" and 1.0 < episode["time_to_success_s"] < 10.0
        with open_recording(Path(episode["recording"])) as recording:
            typed = [m.data for m in recording.messages("/operator/guidance")]
        # The box, typed as an operator types it, then the judge's quit once it saw the lift.
        assert [t["line"] for t in typed] == [episode["guidance"], "quit"] and typed[0]["applied"]
        assert typed[0]["line"].startswith("b ") and typed[0]["parsed"]["command"] == "pick"
