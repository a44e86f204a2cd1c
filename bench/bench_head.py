"""Action head throughput: one chunk = 10 flow steps over 100 actions.

Prints p50/p99 latency and Hz per size, and the ratio against the reference's way of
sampling (the full forward, context projections included, at every step) measured in
the same run. With `--device cuda --real-sizes` it runs the 1024/24/16 head in bf16
and compares eager against a CUDA graph of the 10-step loop, with peak memory.

    .venv/bin/python bench/bench_head.py                    # CPU, tiny + mid
    .venv/bin/python bench/bench_head.py --device cuda --real-sizes [--cuda-graph]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch

from gta_app.policy.action_head import HeadConfig, SoftPromptedTransformer
from gta_app.policy.flow import DEFAULT_STEPS, denoise_loop, draw_noise, sample_actions

NUM_ACTIONS = 100
WRIST_TOKENS = 64  # 256x256 wrist image: 16x16 patches, 2x2 merge

SIZES = {
    "tiny": dict(hidden_size=64, depth=2, num_heads=4, proj_hidden_size=96, feature_dim=128, max_len_seq=256),
    "mid": dict(hidden_size=256, depth=6, num_heads=8, proj_hidden_size=384, feature_dim=512, max_len_seq=512),
    "real": dict(hidden_size=1024, depth=24, num_heads=16, proj_hidden_size=1536, feature_dim=2048, max_len_seq=512),
}


def head_config(size: str) -> HeadConfig:
    return HeadConfig(num_actions=NUM_ACTIONS, num_views=2, use_multilayer_proj=True,
                      use_soft_prompt=False, dim_action=14, dim_proprio=14, **SIZES[size])


def percentiles(fn: Callable[[], object], sync: Callable[[], None], repeats: int) -> tuple[float, float]:
    fn()
    sync()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        samples.append(time.perf_counter() - start)
    return float(np.percentile(samples, 50)), float(np.percentile(samples, 99))


def reference_style(head, vlm, wrist, proprio, generator):
    """Sampling as `_generate_actions_diffusion` does it: `forward` at every step."""
    noise = draw_noise(head, proprio.shape[0], generator=generator, device=proprio.device, dtype=proprio.dtype)
    estimate = torch.zeros_like(noise)
    with torch.inference_mode():
        for i in range(DEFAULT_STEPS, 0, -1):
            t = torch.full((noise.shape[0],), i / DEFAULT_STEPS, device=noise.device, dtype=noise.dtype)
            x_t = noise * t.view(-1, 1, 1) + estimate * (1 - t).view(-1, 1, 1)
            estimate = head(vlm, wrist, x_t, proprio, t)
    return estimate


def report(label: str, p50: float, p99: float, baseline_p50: float | None = None) -> None:
    ratio = f"  x{baseline_p50 / p50:.2f} vs reference-style" if baseline_p50 else ""
    print(f"{label:<34} p50 {p50 * 1e3:8.2f} ms  p99 {p99 * 1e3:8.2f} ms  {1 / p50:7.1f} Hz{ratio}")


def bench(size: str, device: torch.device, dtype: torch.dtype, repeats: int, cuda_graph: bool) -> None:
    config = head_config(size)
    torch.manual_seed(0)
    head = SoftPromptedTransformer(config).to(device=device, dtype=dtype)
    params = sum(p.numel() for p in head.parameters())
    vlm_tokens = head.vlm_token_budget(WRIST_TOKENS)
    vlm = torch.randn(1, vlm_tokens, config.feature_dim, device=device, dtype=dtype)
    wrist = torch.randn(1, WRIST_TOKENS, config.feature_dim, device=device, dtype=dtype)
    proprio = torch.randn(1, config.dim_proprio, device=device, dtype=dtype)
    generator = torch.Generator().manual_seed(0)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    print(f"\n[{size}] {config.hidden_size}/{config.depth}/{config.num_heads}, {params / 1e6:.1f}M params, "
          f"sequence {NUM_ACTIONS}+{vlm_tokens}+{WRIST_TOKENS}, {dtype}, {device}")

    base = percentiles(lambda: reference_style(head, vlm, wrist, proprio, generator), sync, repeats)
    report("reference-style (forward per step)", *base)
    ours = percentiles(lambda: sample_actions(head, vlm, wrist, proprio, generator=generator), sync, repeats)
    report("sample_actions (context once)", *ours, base[0])
    if cuda_graph:
        bench_cuda_graph(head, vlm, wrist, proprio, generator, repeats, ours[0])
    if device.type == "cuda":
        print(f"peak memory {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB")


def bench_cuda_graph(head, vlm, wrist, proprio, generator, repeats, eager_p50) -> None:
    """Capture the 10-step loop once on static buffers; each call refills them and replays."""
    device, dtype = proprio.device, proprio.dtype
    with torch.inference_mode():
        static_context = head.encode_context(vlm, wrist)
        static_noise = draw_noise(head, 1, generator=generator, device=device, dtype=dtype)
        static_proprio = proprio.clone()
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            for _ in range(3):
                denoise_loop(head, static_context, static_proprio, static_noise)
        torch.cuda.current_stream().wait_stream(stream)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            static_out = denoise_loop(head, static_context, static_proprio, static_noise)

    def call():
        with torch.inference_mode():
            static_context.copy_(head.encode_context(vlm, wrist))
            static_noise.copy_(draw_noise(head, 1, generator=generator, device=device, dtype=dtype))
            static_proprio.copy_(proprio)
            graph.replay()
            return static_out

    graph_stats = percentiles(call, torch.cuda.synchronize, repeats)
    report("CUDA graph of the 10-step loop", *graph_stats)
    print(f"CUDA graph vs eager sample_actions: x{eager_p50 / graph_stats[0]:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--real-sizes", action="store_true", help="the 1024/24/16 head (bf16 on CUDA)")
    parser.add_argument("--cuda-graph", action="store_true", help="also time a CUDA graph of the loop")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if args.cuda_graph and device.type != "cuda":
        parser.error("--cuda-graph needs --device cuda")
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    sizes = ["real"] if args.real_sizes else ["tiny", "mid"]
    for size in sizes:
        bench(size, device, dtype, args.repeats, args.cuda_graph)


if __name__ == "__main__":
    main()
