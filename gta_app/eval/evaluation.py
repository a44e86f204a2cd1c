"""An evaluation: every policy row runs the same seeded episodes of one scenario."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from gta_app.config import AppConfig, ConfigError
from gta_app.eval.expert import ExpertPolicy
from gta_app.eval.report import Row
from gta_app.eval.runner import EpisodeResult, PolicyFactory, run_episode
from gta_app.eval.scenarios import episode_spec
from gta_app.policy.checkpoint import CheckpointError
from gta_app.runtime.session import load_policy
from gta_app.sim_policy import with_sim_policy, without_checkpoint
from gta_core.exit_codes import EXIT_INTERRUPTED, EXIT_USAGE

POLICIES = ("checkpoint", "tiny", "expert")


def load_models(config: AppConfig, policies: Sequence[str], seed: int, say: Callable[[str], None]) -> dict[str, Any]:
    """The models the rows run, each loaded once, before any episode starts."""
    models: dict[str, Any] = {}
    for kind in policies:
        if kind == "expert":
            continue
        setup = config if kind == "checkpoint" else without_checkpoint(config)
        try:
            models[kind] = load_policy(setup, seed, say)
        except (CheckpointError, OSError) as exc:
            raise ConfigError(str(exc)) from None
    return models


def policy_factory(config: AppConfig, kind: str, target: str, models: dict[str, Any]) -> PolicyFactory:
    """How an episode gets its policy: a row's loaded model, or the expert made for the
    episode's intended object."""
    if kind == "expert":
        return lambda scene: ExpertPolicy(scene, target, fk_variant=config.arm.fk_variant)
    model = models[kind]
    return lambda scene: model


def evaluate(config: AppConfig, *, scenario: str, episodes: int, seed: int, guidance: str, policies: Sequence[str],
             duration_s: float, typed_at_s: float, output_dir: Path, say: Callable[[str], None]) -> tuple[list[Row], bool]:
    """Run `episodes` seeded episodes (seeds seed .. seed + episodes - 1) per policy. Returns
    the rows and whether Ctrl-C cut the evaluation short (the rows then hold what ran).
    A session that refuses to start (exit code 2) ends the evaluation with its reason."""
    policies = list(dict.fromkeys(policies))  # a row per policy, however often it is named
    unknown = [p for p in policies if p not in POLICIES]
    if unknown:
        raise ConfigError(f"unknown policy {unknown[0]!r}; policies: {', '.join(POLICIES)}")
    config = with_sim_policy(config)  # the checkpoint row runs the shipped one unless told another
    specs = [episode_spec(config, scenario, s, guidance) for s in range(seed, seed + episodes)]
    models = load_models(config, policies, seed, say)
    rows = []
    for kind in policies:
        results: list[EpisodeResult] = []
        for spec in specs:
            folder = output_dir / kind
            folder.mkdir(parents=True, exist_ok=True)
            say(f"{kind}: seed {spec.seed}, {spec.task!r}, counts: {', '.join(sorted(spec.targets))}")
            result = run_episode(
                config, spec, policy_for=policy_factory(config, kind, spec.intended, models),
                policy_name=kind, duration_s=duration_s, recording=folder / f"seed-{spec.seed}.mcap",
                typed_at_s=typed_at_s, log=folder / f"seed-{spec.seed}.log",
            )
            say(f"  {'success' if result.success else 'failed'}: {result.reason}"
                + (f" after {result.time_to_success_s:.1f} s" if result.time_to_success_s is not None else ""))
            if result.exit_code == EXIT_USAGE:
                raise ConfigError(f"{kind}: the episode of seed {spec.seed} could not start (its reason is above)")
            if result.exit_code == EXIT_INTERRUPTED:
                say("interrupted: the episodes that ran are reported")
                return rows + ([Row(kind, tuple(results))] if results else []), True
            results.append(result)
        rows.append(Row(kind, tuple(results)))
    return rows, False
