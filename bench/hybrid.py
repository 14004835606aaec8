"""Hybrid-depth costs on this machine, written as JSON:

1. the learnable-prompt text path at N tokens on the full RN50 text tower: the exact truncated
   context (ours) vs all 77 positions (the authors' code), speed ratio and max |difference|;
2. hybrid_rn50_vitb14 inference at 640x192, batch 1: cached g vs recomputing g every forward
   (the authors' behaviour), beside monodepth2_r18, in one run;
3. parameter counts by part.

Usage: python bench/hybrid.py [--tokens 256] [--repeats 3] [--out bench/results/hybrid.json]
Random weights throughout (speed and shapes do not depend on them).
"""

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from hybriddepth.models import create_depth_net, create_pose_net


def full_context_features(text, token_ids, placeholder, tokens):
    """The authors' path: every prompt through all 77 positions, pooled at the EOT token."""
    context = text.context_length
    ids = torch.zeros(context, dtype=torch.long)
    ids[: len(token_ids)] = token_ids
    x = text.token_embedding(ids).expand(len(tokens), -1, -1).clone()
    x[:, placeholder] = tokens
    x = x + text.positional_embedding
    x = text.transformer(x, attn_mask=text.attn_mask)
    x = text.ln_final(x)[:, len(token_ids) - 1]
    return x @ text.text_projection


def timed(fn, repeats):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def count(module) -> int:
    return sum(p.numel() for p in module.parameters())


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--tokens", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="bench/results/hybrid.json")
    args = parser.parse_args()
    torch.manual_seed(0)
    net = create_depth_net("hybrid_rn50_vitb14", num_tokens=args.tokens).eval()
    prompts, text = net.prompts, net.prompts.text
    with torch.no_grad():
        truncated = text.encode_with_tokens(prompts.token_ids, prompts.placeholder, prompts.tokens)
        full = full_context_features(text, prompts.token_ids, prompts.placeholder, prompts.tokens)
        t_truncated = timed(
            lambda: text.encode_with_tokens(prompts.token_ids, prompts.placeholder, prompts.tokens),
            args.repeats,
        )
        t_full = timed(
            lambda: full_context_features(
                text, prompts.token_ids, prompts.placeholder, prompts.tokens
            ),
            args.repeats,
        )

        image = torch.rand(1, 3, 192, 640)
        baseline = create_depth_net("monodepth2_r18").eval()
        t_cached = timed(lambda: net(image), args.repeats)

        def uncached():
            prompts._cache_key = None  # as the authors' code: the text encoder on every forward
            return net(image)

        t_uncached = timed(uncached, args.repeats)
        t_baseline = timed(lambda: baseline(image), args.repeats)

    encoder = net.encoder
    result = {
        "machine": f"{platform.machine()}, {torch.get_num_threads()} threads, CPU",
        "text_path": {
            "tokens": args.tokens,
            "context_truncated": len(prompts.token_ids),
            "context_full": text.context_length,
            "seconds_truncated": round(t_truncated, 4),
            "seconds_full": round(t_full, 4),
            "speedup": round(t_full / t_truncated, 2),
            "max_abs_difference": float((truncated - full).abs().max()),
        },
        "inference_640x192_batch1": {
            "hybrid_cached_g_seconds": round(t_cached, 4),
            "hybrid_recomputed_g_seconds": round(t_uncached, 4),
            "monodepth2_r18_seconds": round(t_baseline, 4),
            "recomputed_over_cached": round(t_uncached / t_cached, 3),
            "hybrid_cached_over_monodepth2_r18": round(t_cached / t_baseline, 2),
        },
        "parameters": {
            "clip_visual_tower": count(encoder.clip) if encoder.clip is not None else 0,
            "dino_tower": count(encoder.dino) if encoder.dino is not None else 0,
            "fusion": sum(count(m) for m in (encoder.proj, encoder.clip_proj) if m is not None),
            "text_tower_frozen": count(text),
            "depth_tokens": prompts.tokens.numel(),
            "decoder": count(net.decoder),
            "pose_net_posenet_r18": count(create_pose_net("posenet_r18")),
            "total_depth_net": count(net),
            "monodepth2_r18": count(baseline),
        },
    }
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
