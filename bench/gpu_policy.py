"""One-shot GPU check of the app's own policy path at real sizes, random weights (nothing downloaded).

Qwen3-VL-2B (text 2048 x 28 layers, 16/8 heads, vision 1024 x 24) and the 1024/24/16 head
with 100 actions, bf16, built in memory with the tokenizer and image processor of the tiny
checkpoint. It runs what `gta-app run` runs, with the settings it ships (`PolicyConfig()`,
`ControlConfig()`): `Policy.reason` and `Policy.act`, each worker's steps captured as CUDA
graphs on its own thread and stream during its warm-up (`prepare_reasoner`, `prepare_actor`),
and judges the targets on that path only:

- the CoT, 150 forced tokens (random weights never stop on their own): plain (no draft) and
  with draft decoding on a static scene (the same frame again), each against eager plain
  greedy decoding before capture (the baseline), tokens checked against it. In bf16 a pass
  over several tokens rounds differently from one over one token, so a token may flip where
  the baseline's top two logits nearly tie: each check names the first difference and the
  baseline's top-2 margin there, and only a difference at a clear margin is a failure;
- the actor: `act()` eager before capture, then captured;
- together: the app's `ReasonerWorker` and `ActorWorker` on one GPU (each on its own stream)
  feeding a running 200 Hz `ControlLoop`, with its period error;
- peak GPU memory after building the model, capture times, and whether CUDA graphs ran.

Targets on an H100: CoT >= 4 Hz plain and >= 8 Hz with draft decoding on a static scene;
actor >= 30 Hz; together >= 3 Hz and >= 25 Hz with the loop's period error p99 < 1 ms;
peak < 12 GiB. Compiled graphs go to a persistent inductor cache (`--cache-dir`), so a second
run compiles far less. Output is line-buffered: a run cut short keeps what it printed.

    .venv/bin/python bench/gpu_policy.py                 # on the GPU machine, <= 5 minutes
    .venv/bin/python bench/gpu_policy.py --tiny          # CPU, tiny model: runs every step of it
    .venv/bin/python bench/gpu_policy.py --dry-run       # CPU, real depths at zero widths
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

DEFAULT_CACHE = Path.home() / ".cache" / "gta-app" / "inductor"


def _cache_dir_from_argv() -> Path:
    """The inductor cache must be set before torch is imported."""
    if "--cache-dir" in sys.argv:
        return Path(sys.argv[sys.argv.index("--cache-dir") + 1])
    return DEFAULT_CACHE


os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(_cache_dir_from_argv()))
os.environ.setdefault("TORCHINDUCTOR_FX_GRAPH_CACHE", "1")
os.environ.setdefault("TORCHINDUCTOR_AUTOGRAD_CACHE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration  # noqa: E402
from transformers.initialization import no_init_weights  # noqa: E402

from drivers.piper.kinematics import PiperModel  # noqa: E402
from gta_app.config import ControlConfig, PolicyConfig  # noqa: E402
from gta_app.policy.action_head import HeadConfig, SoftPromptedTransformer  # noqa: E402
from gta_app.policy.action_space import build_action_space  # noqa: E402
from gta_app.policy.checkpoint import LoadedCheckpoint, load_checkpoint, load_tokenizer, read_base_config  # noqa: E402
from gta_app.policy.policy import Capture, Policy, cuda_capture  # noqa: E402
from gta_app.policy.prompt import build_instruction, build_prompt  # noqa: E402
from gta_app.policy.reasoner import Reasoner  # noqa: E402
from gta_app.policy.tiny import tiny_gtavla_config, write_tiny_checkpoint  # noqa: E402
from gta_app.policy.vision import ImagePreprocessor  # noqa: E402
from gta_core.messages import ArmState, Frame, Guidance, ReasoningState  # noqa: E402

GIB = 1024**3
QWEN3_VL_VOCAB_ROWS = 151669 + 12  # the real tokenizer plus the CoT tokens: the embedding a checkpoint holds
TASK = "pick up the red cube and put it in the blue bowl"
IMAGE_SIZE = (640, 480)
NEAR_TIE = 0.05  # top-2 logit margin below which a bf16 rounding difference may flip a greedy token


# Widths that cost next to nothing, at the real depth: what is left is the host's cost per call.
ZERO_TEXT = {"hidden_size": 16, "intermediate_size": 16, "num_attention_heads": 2, "num_key_value_heads": 1,
             "head_dim": 8, "mrope_section": [2, 1, 1]}
ZERO_VISION = {"hidden_size": 16, "intermediate_size": 16, "num_heads": 2, "out_hidden_size": 16}
ZERO_HEAD = {"hidden_size": 16, "num_heads": 2, "proj_hidden_size": 16}


def real_vlm_config(base: Qwen3VLConfig, vocab_rows: int = QWEN3_VL_VOCAB_ROWS, *, zero_width: bool = False
                    ) -> Qwen3VLConfig:
    """Qwen3-VL-2B-Instruct's sizes (or its depths at `ZERO_*` widths), with `base`'s special token ids.

    The embedding keeps the real row count (the tied output projection over the whole
    vocabulary is a large part of every decode step); ids the small tokenizer lacks
    decode to nothing.
    """
    text = {"hidden_size": 2048, "intermediate_size": 6144, "num_attention_heads": 16, "num_key_value_heads": 8,
            "head_dim": 128, "mrope_section": [24, 20, 20]}
    vision = {"hidden_size": 1024, "intermediate_size": 4096, "num_heads": 16, "out_hidden_size": 2048}
    if zero_width:
        text, vision = ZERO_TEXT, ZERO_VISION
    return Qwen3VLConfig(
        text_config={
            "vocab_size": vocab_rows, "num_hidden_layers": 28, "max_position_embeddings": 262144,
            "rms_norm_eps": 1e-6, "tie_word_embeddings": True,
            "rope_parameters": {"rope_type": "default", "rope_theta": 5_000_000.0,
                                "mrope_section": text["mrope_section"], "mrope_interleaved": True},
            **{k: v for k, v in text.items() if k != "mrope_section"},
        },
        vision_config={
            "depth": 24, "patch_size": 16, "spatial_merge_size": 2, "temporal_patch_size": 2,
            "num_position_embeddings": 2304, "deepstack_visual_indexes": [5, 11, 17], **vision,
        },
        image_token_id=base.image_token_id, video_token_id=base.video_token_id,
        vision_start_token_id=base.vision_start_token_id, vision_end_token_id=base.vision_end_token_id,
        tie_word_embeddings=True,
    )


@torch.no_grad()
def randomize(module: torch.nn.Module, generator: torch.Generator) -> None:
    """Small random weights, unit norms, zero biases: finite activations at any depth."""
    for name, parameter in module.named_parameters():
        if parameter.ndim > 1:
            parameter.copy_(torch.randn(parameter.shape, generator=generator, device=generator.device) * 0.02)
        elif "norm" in name:
            parameter.fill_(1.0)
        else:
            parameter.zero_()


def real_depth_checkpoint(work_dir: Path, device: torch.device, dtype: torch.dtype, *,
                          zero_width: bool = False) -> LoadedCheckpoint:
    """The checkpoint at real depth (2B VLM, 1024/24/16 head, 100 actions; or `ZERO_*` widths), random weights."""
    checkpoint_dir, base_dir = write_tiny_checkpoint(work_dir)
    head_keys = {"hidden_size": 1024, "num_heads": 16, "proj_hidden_size": 1536} | (ZERO_HEAD if zero_width else {})
    config = tiny_gtavla_config() | head_keys | {
        "num_actions": 100, "depth": 24, "max_len_seq": 512, "cot_max_length": 768,
        "qwen3_torch_dtype": str(dtype).removeprefix("torch."),
    }
    tokenizer = load_tokenizer(base_dir, use_cot=True)
    vlm_config = real_vlm_config(read_base_config(base_dir), zero_width=zero_width)
    width = vlm_config.text_config.hidden_size
    generator = torch.Generator(device).manual_seed(0)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        with no_init_weights(), torch.device(device):
            vlm = Qwen3VLForConditionalGeneration(vlm_config)
        head_config = HeadConfig.from_config(config, vlm_dim=width, vision_dim=vlm_config.vision_config.out_hidden_size)
        with torch.device(device):
            head = SoftPromptedTransformer(head_config)
    finally:
        torch.set_default_dtype(previous)
    randomize(vlm, generator)
    vlm.lm_head.weight = vlm.model.language_model.embed_tokens.weight  # tied, as in Qwen3-VL-2B
    randomize(head, generator)
    vlm.eval()
    params = sum(p.numel() for p in vlm.parameters()) / 1e9, sum(p.numel() for p in head.parameters()) / 1e6
    print(f"random Qwen3-VL at real depth: {params[0]:.3f}B parameters, head {params[1]:.1f}M, {dtype} on {device}")
    return LoadedCheckpoint(
        checkpoint_dir=checkpoint_dir, checkpoint_id="random-qwen3-vl-2b", config=config, vlm=vlm,
        wrist_visual=vlm.model.visual, head=head, action_space=build_action_space(config),
        tokenizer=tokenizer, image_preprocessor=ImagePreprocessor.from_base_model(base_dir),
    )


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.current_stream(device).synchronize()


def timed(fn: Callable[[], object], repeats: int, device: torch.device) -> list[float]:
    """Milliseconds per call, each waited for on this thread's stream."""
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync(device)
        samples.append((time.perf_counter() - start) * 1000.0)
    return samples


def line(name: str, samples: list[float], baseline_p50: float | None = None, extra: str = "") -> float:
    p50, p99 = np.percentile(samples, 50), np.percentile(samples, 99)
    ratio = f"  x{baseline_p50 / p50:5.2f} vs baseline" if baseline_p50 else "  (baseline)"
    print(f"  {name:<40} p50 {p50:8.1f} ms  p99 {p99:8.1f} ms  {1000 / p50:7.2f} Hz{ratio}{extra}")
    return float(p50)


def on_own_thread(device: torch.device, fn: Callable[[], Any]) -> Any:
    """Run `fn` on a fresh thread with its own CUDA stream, as a worker does; its result or its error."""
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            if device.type == "cuda":
                torch.cuda.set_stream(torch.cuda.Stream(device))
            out["value"] = fn()
        except BaseException as error:  # re-raised on the caller's thread
            out["error"] = error

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    if "error" in out:
        raise out["error"]
    return out["value"]


@torch.inference_mode()
def greedy_with_margins(reasoner: Reasoner, rgb: np.ndarray, prompt: str, tokens: int) -> tuple[list[int], list[float]]:
    """Plain greedy decoding (the baseline's tokens) and, per token, the top-2 logit margin in fp32."""
    decoding, step = reasoner.prefill(reasoner.encode(rgb, prompt), tokens + 1)
    ids, margins = [reasoner.cot_start_id], []
    for _ in range(tokens):
        top = step.logits[-1].float().topk(2)
        ids.append(int(top.indices[0]))
        margins.append(float(top.values[0] - top.values[1]))
        if len(ids) <= tokens:
            step = reasoner.forward_tokens(top.indices[:1].view(1, 1), decoding)
    return ids, margins


def verdict(got: tuple[int, ...], reference: list[int], margins: list[float]) -> tuple[bool, str]:
    """(acceptable, what): identical, or differing only where the baseline's top two logits nearly tie."""
    if list(got) == reference:
        return True, "tokens identical"
    first = next((i for i, (a, b) in enumerate(zip(got, reference)) if a != b), min(len(got), len(reference)))
    margin = margins[first - 1] if 0 < first <= len(margins) else float("inf")
    if margin < NEAR_TIE:
        return True, f"tokens identical up to token {first}, a near-tie there (top-2 margin {margin:.3f})"
    return False, f"tokens DIFFER from token {first} at a clear top-2 margin {margin:.3f}: a bug"


def bench_reasoner(policy: Policy, primary: Frame, tokens: int, repeats: int, device: torch.device
                   ) -> dict[str, float]:
    """Eager plain greedy (baseline) on this thread, then the app's captured path on its own thread."""
    prompt = build_prompt(build_instruction(TASK, Guidance(), IMAGE_SIZE), policy.image_tokens(*IMAGE_SIZE))
    reference, margins = greedy_with_margins(policy.reasoner, primary.rgb, prompt, tokens)
    print(f"CoT: {tokens} tokens forced; baseline margins: {sum(m < NEAR_TIE for m in margins)} near-ties "
          f"(top-2 < {NEAR_TIE}), median margin {np.median(margins):.3f}")

    def reason(version: int) -> None:
        policy.reason(primary, TASK, Guidance(), version=version, epoch=0)

    policy.speculative = False
    baseline = line("eager plain greedy (before capture)", timed(lambda: reason(0), max(2, repeats // 3), device))
    results: dict[str, float] = {"baseline_ms": baseline, "tokens_ok": 1.0}

    def captured() -> None:
        start = time.perf_counter()
        note = policy.prepare_reasoner(IMAGE_SIZE, TASK)
        results["capture_s"] = time.perf_counter() - start
        print(f"  {note or 'nothing captured (eager)'}")
        for name, speculative in (("plain", False), ("draft, static scene", True)):
            policy.speculative = speculative
            reason(1)  # the static scene's draft (the same frame's CoT); a warm call for plain
            results[f"{name}_ms"] = line(f"app path, {name}", timed(lambda: reason(2), repeats, device), baseline)
            # The same captured reasoner as `reason` runs it, with the draft the static scene gives it.
            thought = policy.reasoner.think(primary.rgb, prompt, feature_budget=policy.feature_budget(*IMAGE_SIZE),
                                            draft=tuple(reference) if speculative else None)
            fine, what = verdict(thought.token_ids, reference, margins)
            results["tokens_ok"] = min(results["tokens_ok"], float(fine))
            t = thought.timings
            print(f"      {t['forward_passes']:.0f} passes, {t['accepted_tokens']:.0f}/{t['draft_tokens']:.0f} "
                  f"draft tokens accepted; {what}")

    on_own_thread(device, captured)
    return results


def bench_actor(policy: Policy, wrist: Frame, arm: ArmState, state: ReasoningState, repeats: int,
                device: torch.device) -> dict[str, float]:
    """`act()` eager, then captured on its own thread as the actor worker does."""
    print(f"Actor: wrist vision + {PolicyConfig().flow_steps} flow steps x {policy.num_actions} actions, batch 1")
    steps = PolicyConfig().flow_steps
    baseline = line("act() eager (before capture)", timed(lambda: policy.act(wrist, arm, state, steps=steps),
                                                          repeats, device))
    results = {"baseline_ms": baseline}

    def captured() -> None:
        start = time.perf_counter()
        note = policy.prepare_actor(IMAGE_SIZE, steps=steps)
        results["capture_s"] = time.perf_counter() - start
        print(f"  {note or 'nothing captured (eager)'}")
        results["act_ms"] = line("app path, act()", timed(lambda: policy.act(wrist, arm, state, steps=steps),
                                                           repeats, device), baseline)

    on_own_thread(device, captured)
    return results


def bench_together(policy: Policy, seconds: float, device: torch.device) -> dict[str, float]:
    """The app's two workers on one device, each warming up on its own thread and stream, feeding a
    running 200 Hz control loop (the shipped control settings) on a recording arm; static cameras."""
    from bench_control import LIMITS, RecordingArm, StillCamera

    from gta_app.runtime.control import ControlLoop
    from gta_app.runtime.safety import SafetyFilter, WatchdogConfig
    from gta_app.runtime.workers import ActorWorker, ReasonerWorker
    from gta_core.slots import DirectiveHolder, ReasoningCache

    control, steps = ControlConfig(), PolicyConfig().flow_steps
    arm, events = RecordingArm(), []
    safety = SafetyFilter(LIMITS, WatchdogConfig(frame_s=0, reasoning_s=0, chunk_s=0))
    loop = ControlLoop(arm, safety, rate_hz=control.rate_hz, blend_s=control.blend_s, ease_in_s=control.ease_in_s,
                       realtime_priority=control.realtime_priority or None,
                       gil_switch_interval_s=control.gil_switch_interval_s, on_event=events.append)
    primary, wrist = StillCamera("primary"), StillCamera("wrist")
    holder, cache = DirectiveHolder(TASK), ReasoningCache()
    workers = [
        ReasonerWorker(policy, primary, holder, cache, device=str(device), on_event=events.append,
                       warm_up=lambda: policy.prepare_reasoner(IMAGE_SIZE, TASK)),
        ActorWorker(policy, wrist, arm, cache, loop, epoch=lambda: holder.epoch, steps=steps, device=str(device),
                    on_event=events.append, warm_up=lambda: policy.prepare_actor(IMAGE_SIZE, steps=steps)),
    ]
    for camera in (primary, wrist):
        camera.start()
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.ready.wait()
    loop.start()
    begin = [w.stats().cycles for w in workers]
    start = time.perf_counter()
    time.sleep(seconds)
    cycles = [w.stats().cycles - b for w, b in zip(workers, begin)]
    elapsed = time.perf_counter() - start
    for worker in workers:
        worker.stop()
    loop.stop()
    for camera in (primary, wrist):
        camera.stop()
    for event in events:
        print(f"  [{event.kind}] {event.message}")
    stats = loop.stats()
    error = stats.period_error_us
    result = {"reason_hz": cycles[0] / elapsed, "act_hz": cycles[1] / elapsed, "p99_us": error["p99"],
              "max_us": error["max"], "failed": float(any(w.error for w in workers))}
    print(f"Together, {elapsed:.1f} s: reasoner {result['reason_hz']:.2f} Hz, actor {result['act_hz']:.2f} Hz, "
          f"control period error p50 {error['p50']:.0f} us, p99 {error['p99']:.0f} us, max {error['max']:.0f} us, "
          f"{stats.missed_deadlines} missed of {stats.ticks} ticks")
    return result


def graphs_report(device: torch.device) -> str:
    """Whether CUDA graphs ran: inductor's count of graphs it skipped, and why it logs."""
    if device.type != "cuda":
        return "CUDA graphs: not on this device (the compiled path ran with dynamo's eager backend)"
    from torch._dynamo.utils import counters

    skips = counters["inductor"].get("cudagraph_skips", 0)
    return f"CUDA graphs: {'used' if not skips else f'{skips} compiled graph(s) ran WITHOUT CUDA graphs'}"


def judge(name: str, value: float, target: float, unit: str, above: bool = True) -> bool:
    ok = value >= target if above else value < target
    print(f"Target {name} {'>=' if above else '<'} {target:g} {unit}: {value:.2f} {unit} {'PASS' if ok else 'MISS'}")
    return ok


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="the tiny checkpoint on the CPU: runs every step")
    parser.add_argument("--dry-run", action="store_true",
                        help="the real depths at zero widths, fp32 on the CPU: every step of the GPU run's code")
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--tokens", type=int, default=150, help="forced CoT length")
    parser.add_argument("--repeats", type=int, default=6)
    parser.add_argument("--together-seconds", type=float, default=10.0)
    parser.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE, help="persistent inductor cache")
    args = parser.parse_args()
    sys.stdout.reconfigure(line_buffering=True)
    began = time.perf_counter()
    if args.tiny or args.dry_run:
        args.device, args.tokens = "cpu", min(args.tokens, 16)
        args.repeats, args.together_seconds = min(args.repeats, 3), min(args.together_seconds, 3.0)
        torch.set_num_threads(1)
    device = torch.device(args.device)
    torch.backends.cuda.matmul.allow_tf32 = True
    print(f"torch {torch.__version__}, device {device}"
          + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else "")
          + f", inductor cache {os.environ['TORCHINDUCTOR_CACHE_DIR']}")
    shipped = PolicyConfig()
    with tempfile.TemporaryDirectory() as work:
        if args.tiny or args.dry_run:
            loaded = (load_checkpoint(*write_tiny_checkpoint(Path(work))) if args.tiny
                      else real_depth_checkpoint(Path(work), device, torch.float32, zero_width=True))
            capture = Capture(backend="eager", mode=None)  # the CPU stand-in for inductor + CUDA graphs
            reasoner_capture = actor_capture = capture
        else:
            loaded = real_depth_checkpoint(Path(work), device, torch.bfloat16)
            reasoner_capture = actor_capture = cuda_capture(shipped.cuda_graphs, device)
    policy = Policy(loaded, speculative=shipped.speculative, reasoner_capture=reasoner_capture,
                    actor_capture=actor_capture, arm=PiperModel())
    policy.reasoner.cot_max_length = args.tokens + 1  # random weights never stop on their own
    print(f"shipped settings: speculative {shipped.speculative}, cuda_graphs {shipped.cuda_graphs}, "
          f"max span {policy.reasoner.max_span}, flow steps {shipped.flow_steps}; execution {policy.execution}")
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        print(f"model on the GPU: {torch.cuda.memory_allocated(device) / GIB:.2f} GiB")
    rng = np.random.default_rng(0)
    primary = Frame("primary", 1, 0, rng.integers(0, 256, (IMAGE_SIZE[1], IMAGE_SIZE[0], 3), dtype=np.uint8))
    wrist = Frame("wrist", 2, 0, rng.integers(0, 256, (IMAGE_SIZE[1], IMAGE_SIZE[0], 3), dtype=np.uint8))
    arm = ArmState(stamp_ns=2, q=np.array([0.0, 1.2, -1.0, 0.0, 0.3, 0.0]), gripper_m=0.03,
                   enabled=(True,) * 7, ctrl_mode=1, arm_status=0)

    state = policy.reason(wrist, TASK, Guidance(), version=1, epoch=0)  # eager: the head's features for the actor
    cot = bench_reasoner(policy, primary, args.tokens, args.repeats, device)
    act = bench_actor(policy, wrist, arm, state, args.repeats, device)
    together = bench_together(policy, args.together_seconds, device)
    print(graphs_report(device) + f"; execution after warm-up {policy.execution}")
    print(f"capture: reasoner {cot.get('capture_s', 0):.1f} s, actor {act.get('capture_s', 0):.1f} s; "
          f"whole run {time.perf_counter() - began:.0f} s")
    print(f"Identical tokens (near-ties excepted): {'PASS' if cot['tokens_ok'] else 'FAIL'}")
    if device.type != "cuda":
        print("(on the CPU: the targets are for the real sizes on a GPU)")
        return
    judge(f"CoT {args.tokens} tokens, plain", 1000.0 / cot["plain_ms"], 4, "Hz")
    judge(f"CoT {args.tokens} tokens, draft decoding, static scene", 1000.0 / cot["draft, static scene_ms"], 8, "Hz")
    judge("actor", 1000.0 / act["act_ms"], 30, "Hz")
    judge("together: reasoner", together["reason_hz"], 3, "Hz")
    judge("together: actor", together["act_hz"], 25, "Hz")
    judge("together: control period error p99", together["p99_us"] / 1000.0, 1, "ms", above=False)
    # Over the whole run: the graphs the timed sections recorded on their own threads are counted
    # beside the workers' own, so this is an upper bound for the app's.
    peak = torch.cuda.max_memory_allocated(device) / GIB
    reserved = torch.cuda.max_memory_reserved(device) / GIB
    judge(f"peak GPU memory ({reserved:.2f} GiB reserved)", peak, 12, "GiB", above=False)


if __name__ == "__main__":
    main()
