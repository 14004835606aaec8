"""The learnable depth prompts' text pass, with the template's shared prefix computed once or
with the whole prompts through the text transformer, written as JSON.

``hybrid_rn50_vitb14``'s prompts (256 learnable words in "This patch appears to be X", through
the frozen CLIP RN50 text encoder) run on every training forward. Under the causal mask the
words before the placeholder have the same states in every prompt, so ``TextTower`` computes
them once (``encode_with_tokens``); ``whole`` runs the whole prompts through the transformer as
before, for comparison. Both in one process, alternated, random weights (speed does not depend
on them); the minimum over ``--repeats`` of a forward and of its backward to the words.

Usage: python bench/prompts.py [--device cpu|cuda] [--repeats 5] [--out bench/results/prompts.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from hybriddepth.models import create_depth_net
from inference import machine_name, synchroniser  # bench/, beside this script


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default="bench/results/prompts.json")
    args = parser.parse_args()
    device = torch.device(args.device)
    sync = synchroniser(device)

    prompts = create_depth_net("hybrid_rn50_vitb14").prompts.to(device)
    text, token_ids, at = prompts.text, prompts.token_ids, prompts.placeholder

    def shared(words: torch.Tensor) -> torch.Tensor:
        return text.encode_with_tokens(token_ids, at, words)

    def whole(words: torch.Tensor) -> torch.Tensor:
        template = text.token_embedding(token_ids).expand(len(words), -1, -1)
        x = torch.cat([template[:, :at], words[:, None], template[:, at + 1 :]], dim=1)
        return text._encode_embeddings(x, torch.full((len(words),), x.shape[1] - 1, device=device))

    paths = {"shared_prefix": shared, "whole": whole}
    times = {name: {"forward": [], "backward": []} for name in paths}
    for _ in range(args.repeats + 1):  # the first round warms up
        for name, encode in paths.items():
            words = prompts.tokens.detach().clone().requires_grad_(True)
            sync()
            start = time.perf_counter()
            features = encode(words)
            sync()
            middle = time.perf_counter()
            features.square().sum().backward()
            sync()
            times[name]["forward"].append(middle - start)
            times[name]["backward"].append(time.perf_counter() - middle)
    best = {
        name: {part: round(min(t[1:]), 4) for part, t in parts.items()}
        for name, parts in times.items()
    }
    result = {
        "machine": machine_name(device),
        "prompts": len(prompts.tokens),
        "template_tokens": len(token_ids),
        "placeholder_at": at,
        "seconds": best,
        "speedup": {
            part: round(best["whole"][part] / best["shared_prefix"][part], 2)
            for part in ("forward", "backward")
        },
    }
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
