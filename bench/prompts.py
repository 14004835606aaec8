"""The learnable depth prompts' text pass, with the template's shared prefix computed once or
with the whole prompts through the text transformer, written as JSON.

``hybrid_rn50_vitb14``'s prompts (256 learnable words in "This patch appears to be X", through
the frozen CLIP RN50 text encoder) run on every training forward. Under the causal mask the
words before the placeholder have the same states in every prompt, so ``TextTower`` computes
them once (``encode_with_tokens``); ``whole`` runs the whole prompts through the transformer as
before, for comparison. Both in one process, alternated, random weights (speed does not depend
on them); the minimum over ``--repeats`` of a forward and of its backward to the words.

Also, in the same process:

- ``fold_seconds``: making the inference form, ``for_inference()`` (its text pass, as on export)
  against ``for_inference(fold=False)`` (a zero ALIGN weight, what loading a folded file builds);
- with ``--monovifi-step``: one full-size ``monovifi_hybrid`` training step (batch 1, 640x192,
  IFRNet-L, the affine views; about a minute each on CPU) with its prompts' text pass shared by
  the step's encodes (``DepthPrompts.computed_once``) against one pass per encode, alternated.

Usage: python bench/prompts.py [--device cpu|cuda] [--repeats 5] [--monovifi-step]
       [--out bench/results/prompts.json]
"""

from __future__ import annotations

import argparse
import json
import random
import tempfile
import time
from pathlib import Path

import torch

from hybriddepth.checkpoint import VFI_FILE, NetworkCard, save_network
from hybriddepth.config import config_to_dict, load_config
from hybriddepth.models import create_depth_net, create_vfi_net
from inference import machine_name, synchroniser  # bench/, beside this script


def _minimum(paths: dict, repeats: int, sync) -> dict[str, float]:
    """The minimum seconds of each of ``paths``' calls over ``repeats`` rounds, alternated, after
    one round of warm-up."""
    times = {name: [] for name in paths}
    for _ in range(repeats + 1):
        for name, run in paths.items():
            sync()
            start = time.perf_counter()
            run()
            sync()
            times[name].append(time.perf_counter() - start)
    return {name: round(min(t[1:]), 4) for name, t in times.items()}


def _monovifi_step(device: torch.device, repeats: int, sync) -> dict[str, float]:
    """A full-size Mono-ViFI w/ Hybrid-depth step, shared text pass against one per encode."""
    from train_step import world_batch  # bench/, beside this script

    from hybriddepth.train.monovifi import MonoViFiTask

    with tempfile.TemporaryDirectory() as tmp:
        vfi = Path(tmp) / VFI_FILE
        save_network(vfi, create_vfi_net("ifrnet_l"), NetworkCard("vfi", "ifrnet_l", {}, 192, 640))
        random_weights = "{clip_weights: null, dino_weights: null, num_tokens: 256}"
        config = load_config(
            "monovifi_hybrid",
            [
                f"vifi.vfi_from={vfi}",
                f"run_dir={tmp}/run",
                f"model.depth_args={random_weights}",
                "model.init_from=",
                "model.pose_args={pretrained: false}",
            ],
        )
        task = MonoViFiTask(config_to_dict(config)).train().to(device)
    batch = world_batch(1, 192, 640)
    batch = {
        k: {s: v.to(device) for s, v in x.items()} if isinstance(x, dict) else x.to(device)
        for k, x in batch.items()
    }
    optimizer = torch.optim.Adam([p for p in task.parameters() if p.requires_grad], lr=1e-6)

    def step(losses) -> None:
        random.seed(0)
        torch.manual_seed(0)
        loss = losses(batch)[0]["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    paths = {"shared": lambda: step(task.compute_losses), "per_encode": lambda: step(task._losses)}
    return _minimum(paths, repeats, sync)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--monovifi-step", action="store_true")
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
    times: dict[str, dict[str, list]] = {name: {"forward": [], "backward": []} for name in paths}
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
    net = create_depth_net("hybrid_rn50_vitb14").to(device).eval()

    def inference_form(fold: bool):
        with torch.no_grad():
            net.prompts.tokens.add_(0.0)  # moves its version: no cached g, as in a fresh net
        net.for_inference(fold=fold)

    fold_seconds = _minimum(
        {"text_pass": lambda: inference_form(True), "zero_weight": lambda: inference_form(False)},
        args.repeats,
        sync,
    )
    result["fold_seconds"] = fold_seconds
    if args.monovifi_step:
        step = _monovifi_step(device, min(args.repeats, 2), sync)
        result["monovifi_step_seconds"] = step
        result["monovifi_step_speedup"] = round(step["per_encode"] / step["shared"], 2)
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
