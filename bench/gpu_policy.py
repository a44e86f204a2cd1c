"""One-shot GPU benchmark of the policy at real sizes, random weights (nothing downloaded).

Qwen3-VL-2B (text 2048 x 28 layers, 16/8 heads, vision 1024 x 24) and the 1024/24/16
head with 100 actions, bf16, built in memory with the tokenizer and image processor of the
tiny checkpoint. Random weights never emit <|cot_end|>, so every thought decodes exactly
`--tokens` tokens. It prints, each as p50/p99 and against plain cached greedy decoding:

- the CoT: plain DynamicCache, static KV cache, static cache + compiled step (CUDA graphs);
- speculative CoT decoding against plain greedy, per span cap: the draft is the model's own
  previous greedy CoT for the same image (the static scene; random weights never repeat a
  trained model's CoT otherwise), that CoT with one token in 20 changed (coordinates moved),
  and another image's CoT (a useless draft: the overhead); tokens checked identical;
- the actor: `act()` (wrist vision + 10 flow steps) eager, and with the head's denoising
  step compiled (CUDA graphs);
- both at once on one GPU: two threads, each on its own CUDA stream;
- peak GPU memory.

Targets on an H100: CoT >= 4 Hz, head >= 30 Hz, peak < 12 GiB.

    .venv/bin/python bench/gpu_policy.py                 # on the GPU machine
    .venv/bin/python bench/gpu_policy.py --tiny          # CPU, tiny model: exercises every path
"""

from __future__ import annotations

import argparse
from contextlib import nullcontext
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration
from transformers.initialization import no_init_weights

from gta_app.messages import ArmState, Frame, Guidance
from gta_app.policy.action_head import HeadConfig, SoftPromptedTransformer
from gta_app.policy.action_space import build_action_space
from gta_app.policy.checkpoint import LoadedCheckpoint, load_tokenizer, read_base_config
from gta_app.policy.flow import sample_actions
from gta_app.policy.policy import Policy
from gta_app.policy.prompt import build_instruction, build_prompt
from gta_app.policy.reasoner import Reasoner
from gta_app.policy.speculative import default_max_span
from gta_app.policy.tiny import tiny_gtavla_config, write_tiny_checkpoint
from gta_app.policy.vision import ImagePreprocessor

GIB = 1024**3
QWEN3_VL_VOCAB_ROWS = 151669 + 12  # the real tokenizer plus the CoT tokens: the embedding a checkpoint holds
TASK = "pick up the red cube and put it in the blue bowl"


def real_vlm_config(base: Qwen3VLConfig, vocab_rows: int = QWEN3_VL_VOCAB_ROWS) -> Qwen3VLConfig:
    """Qwen3-VL-2B-Instruct's sizes, with the special token ids of `base`'s tokenizer.

    The embedding keeps the real row count (the tied output projection over the whole
    vocabulary is a large part of every decode step); ids the small tokenizer lacks
    decode to nothing.
    """
    return Qwen3VLConfig(
        text_config={
            "vocab_size": vocab_rows, "hidden_size": 2048, "intermediate_size": 6144,
            "num_hidden_layers": 28, "num_attention_heads": 16, "num_key_value_heads": 8,
            "head_dim": 128, "max_position_embeddings": 262144, "rms_norm_eps": 1e-6,
            "rope_parameters": {"rope_type": "default", "rope_theta": 5_000_000.0,
                                "mrope_section": [24, 20, 20], "mrope_interleaved": True},
            "tie_word_embeddings": True,
        },
        vision_config={
            "depth": 24, "hidden_size": 1024, "intermediate_size": 4096, "num_heads": 16,
            "out_hidden_size": 2048, "patch_size": 16, "spatial_merge_size": 2,
            "temporal_patch_size": 2, "num_position_embeddings": 2304,
            "deepstack_visual_indexes": [5, 11, 17],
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


def real_size_policy(work_dir: Path, device: torch.device) -> Policy:
    """The policy at real sizes: tiny tokenizer and processor, 2B VLM, 1024/24/16 head, bf16."""
    checkpoint_dir, base_dir = write_tiny_checkpoint(work_dir)
    config = tiny_gtavla_config() | {
        "num_actions": 100, "hidden_size": 1024, "depth": 24, "num_heads": 16, "max_len_seq": 512,
        "proj_hidden_size": 1536, "cot_max_length": 768, "qwen3_torch_dtype": "bfloat16",
    }
    tokenizer = load_tokenizer(base_dir, use_cot=True)
    vlm_config = real_vlm_config(read_base_config(base_dir))
    generator = torch.Generator(device).manual_seed(0)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.bfloat16)
    try:
        with no_init_weights(), torch.device(device):
            vlm = Qwen3VLForConditionalGeneration(vlm_config)
        head_config = HeadConfig.from_config(config, vlm_dim=2048, vision_dim=2048)
        with torch.device(device):
            head = SoftPromptedTransformer(head_config)
    finally:
        torch.set_default_dtype(previous)
    randomize(vlm, generator)
    vlm.lm_head.weight = vlm.model.language_model.embed_tokens.weight  # tied, as in Qwen3-VL-2B
    randomize(head, generator)
    vlm.eval()
    loaded = LoadedCheckpoint(
        checkpoint_dir=checkpoint_dir, checkpoint_id="random-qwen3-vl-2b", config=config, vlm=vlm,
        wrist_visual=vlm.model.visual, head=head,
        action_space=build_action_space(config),
        tokenizer=tokenizer, image_preprocessor=ImagePreprocessor.from_base_model(base_dir),
    )
    params = sum(p.numel() for p in vlm.parameters()) / 1e9, sum(p.numel() for p in head.parameters()) / 1e6
    print(f"random Qwen3-VL: {params[0]:.2f}B parameters, head {params[1]:.0f}M, bf16 on {device}")
    return Policy(loaded)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.current_stream(device).synchronize()


def timed(fn: Callable[[], object], repeats: int, warmup: int, device: torch.device) -> list[float]:
    for _ in range(warmup):
        fn()
    sync(device)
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
    print(f"  {name:<44} p50 {p50:8.1f} ms  p99 {p99:8.1f} ms  {1000 / p50:7.2f} Hz{ratio}{extra}")
    return float(p50)


def bench_cot(policy: Policy, primary: Frame, tokens: int, args: argparse.Namespace,
              device: torch.device) -> tuple[float, Reasoner]:
    """Each variant decodes the same forced number of tokens; returns the fastest (p50 ms, reasoner)."""
    loaded = policy.loaded
    instruction = build_instruction(TASK, Guidance(), (primary.rgb.shape[1], primary.rgb.shape[0]))
    prompt = build_prompt(instruction, policy.image_tokens(*primary.size))
    print(f"CoT: {tokens} tokens forced after a {64}-image-token prompt")
    variants: list[tuple[str, Callable[[], Reasoner]]] = [
        ("plain cached greedy (DynamicCache)", lambda: policy.reasoner),
        ("static KV cache", lambda: Reasoner(loaded.vlm, loaded.tokenizer, loaded.image_preprocessor,
                                             layers=policy.reasoner.layers, static_cache=True)),
    ]

    def compiled() -> Reasoner:
        reasoner = Reasoner(loaded.vlm, loaded.tokenizer, loaded.image_preprocessor, layers=policy.reasoner.layers)
        if device.type == "cuda":
            reasoner.compile_decode(mode="reduce-overhead")
        else:
            reasoner.compile_decode(mode="default", backend="eager")
        return reasoner

    label = "CUDA graphs" if device.type == "cuda" else "dynamo, eager backend"
    variants.append((f"static cache + compiled step ({label})", compiled))
    baseline = None
    best = (float("inf"), policy.reasoner)
    for name, make in variants:
        try:
            reasoner = make()
            last: dict[str, float] = {}

            def think() -> None:
                last.update(reasoner.think(primary.rgb, prompt, decode_tokens=tokens,
                                           feature_budget=policy.feature_budget(*primary.size)).timings)

            samples = timed(think, args.repeats, args.warmup, device)
            rate = tokens * 1000.0 / last["decode_ms"]
            p50 = line(name, samples, baseline, f"  {rate:6.1f} tok/s decode, prefill {last['prefill_ms']:.1f} ms")
            baseline = baseline or p50
            best = min(best, (p50, reasoner), key=lambda item: item[0])
        except Exception as error:  # one variant failing must not hide the others
            print(f"  {name:<44} FAILED: {type(error).__name__}: {str(error)[:300]}")
    return best


def changed_every(tokens: tuple[int, ...], every: int, vocab_rows: int) -> list[int]:
    """`tokens` with every `every`-th generated id replaced by another: a CoT with a few coordinates moved."""
    out = list(tokens)
    for i in range(every, len(out), every):
        out[i] = (out[i] + 1) % vocab_rows
    return out


def draft_line(label: str, reasoner: Reasoner, draft: tuple[int, ...] | list[int], reference, primary: Frame,
               prompt: str, tokens: int, baseline: float, device: torch.device) -> float:
    """Time one speculative variant on one draft, and say whether it decoded what plain greedy did."""
    last: dict[str, object] = {}

    def think() -> None:
        last["thought"] = reasoner.think(primary.rgb, prompt, decode_tokens=tokens, draft=draft)

    samples = timed(think, 3, 1, device)
    thought = last["thought"]
    if thought.token_ids == reference.token_ids:
        gap = (thought.features.float() - reference.features.float()).abs().max().item()
        verdict = f"identical, max |features - plain| {gap:.2g}"
    else:
        first = next(i for i, (a, b) in enumerate(zip(thought.token_ids, reference.token_ids)) if a != b)
        verdict = f"DIFFER from token {first}"
    t = thought.timings
    return line(label, samples, baseline, f"  {t['forward_passes']:.0f} passes, "
                f"{t['accepted_tokens']:.0f}/{t['draft_tokens']:.0f} accepted, {verdict}")


def bench_speculative(policy: Policy, primary: Frame, other: Frame, tokens: int, args: argparse.Namespace,
                      device: torch.device) -> float:
    """Draft decoding against plain cached greedy on the same forced length; returns the static-scene p50 ms."""
    loaded, plain = policy.loaded, policy.reasoner
    instruction = build_instruction(TASK, Guidance(), (primary.rgb.shape[1], primary.rgb.shape[0]))
    prompt = build_prompt(instruction, policy.image_tokens(*primary.size))
    reference = plain.think(primary.rgb, prompt, decode_tokens=tokens)
    rows = loaded.vlm.get_input_embeddings().num_embeddings
    every = min(20, max(2, tokens // 4))
    drafts = {
        "static scene (own previous CoT)": reference.token_ids,
        f"1 token in {every} changed": changed_every(reference.token_ids, every, rows),
        "another image's CoT": plain.think(other.rgb, prompt, decode_tokens=tokens).token_ids,
    }
    print(f"Speculative CoT: {tokens} tokens forced; 3 repeats per variant")
    baseline = line("plain cached greedy (DynamicCache)", timed(
        lambda: plain.think(primary.rgb, prompt, decode_tokens=tokens), args.repeats, args.warmup, device))

    def reasoner(cap: int, compiled: bool) -> Reasoner:
        made = Reasoner(loaded.vlm, loaded.tokenizer, loaded.image_preprocessor, layers=plain.layers, max_span=cap)
        if compiled and device.type == "cuda":
            made.compile_decode(mode="reduce-overhead")
        elif compiled:
            made.compile_decode(mode="default", backend="eager")
        return made

    default = default_max_span(device)
    variants = [(cap, False) for cap in sorted({default, 8})] + [(default, True)]
    static_ms = float("inf")
    for cap, compiled in variants:
        label = f"cap {cap}" + (", compiled step" if compiled else "")
        try:
            made = reasoner(cap, compiled)
            for name, draft in drafts.items():
                p50 = draft_line(f"{label}: {name}", made, draft, reference, primary, prompt, tokens, baseline,
                                 device)
                if draft is reference.token_ids:
                    static_ms = min(static_ms, p50)
        except Exception as error:  # one variant failing must not hide the others
            print(f"  {label} FAILED: {type(error).__name__}: {str(error)[:300]}")
    return static_ms


def bench_actor(policy: Policy, wrist: Frame, arm: ArmState, state, args, device) -> float:
    print(f"Actor: wrist vision + 10 flow steps x {policy.num_actions} actions, batch 1")
    act = line("act() eager", timed(lambda: policy.act(wrist, arm, state), args.repeats, args.warmup, device))
    features = state.features[None].to(policy.actor_device)
    wrist_features = policy.wrist_encoder(policy.loaded.image_preprocessor(wrist.rgb))[None]
    proprio = torch.zeros(1, policy.head.config.dim_proprio, device=policy.actor_device)

    def head_only() -> None:
        sample_actions(policy.head, features, wrist_features, proprio, generator=policy.generator)

    head_eager = line("head only (sample_actions) eager", timed(head_only, args.repeats, args.warmup, device))
    best = min(act, head_eager)
    eager_denoise = policy.head.denoise
    try:
        policy.head.denoise = (torch.compile(eager_denoise, mode="reduce-overhead", dynamic=False)
                               if device.type == "cuda" else torch.compile(eager_denoise, backend="eager"))
        label = "CUDA graphs" if device.type == "cuda" else "dynamo, eager backend"
        head_graph = line(f"head only, compiled step ({label})",
                          timed(head_only, args.repeats, args.warmup, device), head_eager)
        act_graph = line("act() with the compiled step", timed(lambda: policy.act(wrist, arm, state), args.repeats,
                                                                args.warmup, device), act)
        best = min(best, head_graph, act_graph)
    except Exception as error:
        print(f"  compiled head step FAILED: {type(error).__name__}: {str(error)[:300]}")
        policy.head.denoise = eager_denoise
    return best


def bench_together(policy: Policy, reasoner: Reasoner, primary: Frame, wrist: Frame, arm: ArmState, state,
                   tokens: int, seconds: float, device: torch.device) -> tuple[float, float] | None:
    """Reasoner and actor looping at once, each thread on its own CUDA stream."""
    prompt = build_prompt(state.instruction, policy.image_tokens(*primary.size))
    stop = threading.Event()
    counts = {"reason": 0, "act": 0}
    errors: list[BaseException] = []

    def loop(name: str, fn: Callable[[], object]) -> None:
        stream = torch.cuda.Stream(device) if device.type == "cuda" else None
        try:
            with torch.cuda.stream(stream) if stream is not None else nullcontext():
                while not stop.is_set():
                    fn()
                    counts[name] += 1
        except BaseException as error:  # reported below
            errors.append(error)
            stop.set()

    threads = [
        threading.Thread(target=loop, args=("reason", lambda: reasoner.think(
            primary.rgb, prompt, decode_tokens=tokens, feature_budget=policy.feature_budget(*primary.size)))),
        threading.Thread(target=loop, args=("act", lambda: policy.act(wrist, arm, state))),
    ]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    time.sleep(seconds)
    stop.set()
    for thread in threads:
        thread.join()
    elapsed = time.perf_counter() - start
    if errors:
        print(f"  together FAILED: {type(errors[0]).__name__}: {str(errors[0])[:300]}")
        return None
    reason_hz, act_hz = counts["reason"] / elapsed, counts["act"] / elapsed
    print(f"Together on one device, two streams, {elapsed:.1f} s: CoT {reason_hz:.2f} Hz, act {act_hz:.2f} Hz")
    return reason_hz, act_hz


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="tiny checkpoint on the CPU (exercises the code paths)")
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--tokens", type=int, default=150, help="forced CoT length")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--together-seconds", type=float, default=10.0)
    args = parser.parse_args()
    if args.tiny:
        args.device, args.tokens = "cpu", min(args.tokens, 16)
        args.repeats, args.warmup, args.together_seconds = min(args.repeats, 3), 1, min(args.together_seconds, 2.0)
        torch.set_num_threads(1)
    device = torch.device(args.device)
    torch.backends.cuda.matmul.allow_tf32 = True
    print(f"torch {torch.__version__}, device {device}"
          + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""))

    with tempfile.TemporaryDirectory() as work:
        if args.tiny:
            policy = Policy.load(*write_tiny_checkpoint(Path(work)))
        else:
            policy = real_size_policy(Path(work), device)
    rng = np.random.default_rng(0)
    primary = Frame("primary", 1, 0, rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))
    wrist = Frame("wrist", 2, 0, rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))
    arm = ArmState(stamp_ns=2, q=np.array([0.0, 1.2, -1.0, 0.0, 0.3, 0.0]), gripper_m=0.03,
                   enabled=(True,) * 7, ctrl_mode=1, arm_status=0)
    policy.reasoner.cot_max_length = args.tokens + 1  # random weights never stop on their own
    state = policy.reason(primary, TASK, Guidance(), version=1, epoch=0)

    cot_ms, reasoner = bench_cot(policy, primary, args.tokens, args, device)
    other = Frame("primary", 3, 1, rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))
    static_ms = bench_speculative(policy, primary, other, args.tokens, args, device)
    eager_denoise = policy.head.denoise
    head_ms = bench_actor(policy, wrist, arm, state, args, device)
    together = bench_together(policy, reasoner, primary, wrist, arm, state, args.tokens, args.together_seconds, device)
    if together is None:
        print("  retrying together with the eager reasoner and head")
        policy.head.denoise = eager_denoise
        bench_together(policy, policy.reasoner, primary, wrist, arm, state, args.tokens, args.together_seconds, device)

    cot_hz, head_hz = 1000.0 / cot_ms, 1000.0 / head_ms
    if args.tiny:
        return  # the targets are for the real sizes
    print(f"Target CoT >= 4 Hz ({args.tokens} tokens): {cot_hz:.2f} Hz {'PASS' if cot_hz >= 4 else 'MISS'}")
    print(f"Speculative CoT on a static scene: {1000.0 / static_ms:.2f} Hz")
    print(f"Target head >= 30 Hz: {head_hz:.2f} Hz {'PASS' if head_hz >= 30 else 'MISS'}")
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device) / GIB
        reserved = torch.cuda.max_memory_reserved(device) / GIB
        print(f"Peak GPU memory: {peak:.2f} GiB allocated, {reserved:.2f} GiB reserved "
              f"(target < 12 GiB: {'PASS' if peak < 12 else 'MISS'})")


if __name__ == "__main__":
    main()
