"""An evaluation: every policy row runs the same seeded episodes of one scenario."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from gta_app.config import AppConfig, ConfigError
from gta_app.eval.expert import ExpertPolicy
from gta_app.eval.report import Row
from gta_app.eval.runner import EpisodeResult, PolicyFactory, run_episode
from gta_app.eval.scenarios import episode_spec
from gta_app.runtime.session import load_policy

POLICIES = ("checkpoint", "tiny", "expert")


def policy_factory(config: AppConfig, kind: str, target: str, seed: int, say: Callable[[str], None],
                   loaded: dict[str, object]) -> PolicyFactory:
    """How a row gets its policy: a model is loaded once per row (`loaded` keeps it), the
    expert is made per episode for that episode's intended object."""
    if kind == "expert":
        return lambda scene: ExpertPolicy(scene, target, fk_variant=config.arm.fk_variant)
    if kind not in loaded:
        setup = config if kind == "checkpoint" else config.model_copy(
            update={"policy": config.policy.model_copy(update={"checkpoint": None})})
        loaded[kind] = load_policy(setup, seed, say)
    model = loaded[kind]
    return lambda scene: model


def evaluate(config: AppConfig, *, scenario: str, episodes: int, seed: int, guidance: str, policies: Sequence[str],
             duration_s: float, typed_at_s: float, output_dir: Path, say: Callable[[str], None]) -> list[Row]:
    """Run `episodes` seeded episodes (seeds seed .. seed + episodes - 1) per policy."""
    unknown = [p for p in policies if p not in POLICIES]
    if unknown:
        raise ConfigError(f"unknown policy {unknown[0]!r}; policies: {', '.join(POLICIES)}")
    if "checkpoint" in policies and config.policy.checkpoint is None:
        raise ConfigError("--policy checkpoint needs --checkpoint DIR (and --base-model DIR)")
    specs = [episode_spec(config, scenario, s, guidance) for s in range(seed, seed + episodes)]
    rows = []
    for kind in policies:
        loaded: dict[str, object] = {}
        results: list[EpisodeResult] = []
        for spec in specs:
            folder = output_dir / kind
            folder.mkdir(parents=True, exist_ok=True)
            say(f"{kind}: seed {spec.seed}, {spec.task!r}, counts: {', '.join(sorted(spec.targets))}")
            result = run_episode(
                config, spec, policy_for=policy_factory(config, kind, spec.intended, seed, say, loaded),
                policy_name=kind, duration_s=duration_s, recording=folder / f"seed-{spec.seed}.mcap",
                typed_at_s=typed_at_s, log=folder / f"seed-{spec.seed}.log",
            )
            say(f"  {'success' if result.success else 'failed'}: {result.reason}"
                + (f" after {result.time_to_success_s:.1f} s" if result.time_to_success_s is not None else ""))
            results.append(result)
        rows.append(Row(kind, tuple(results)))
    return rows
