"""Does the suite catch a broken core? Deliberate faults in the geometry, the losses, the metrics,
the evaluation protocol, the cost volume and the BEV lift, pooling, head and image warp, each run
against the tests of its module.

    .venv/bin/python tests/mutation_check.py [--only NAME ...] [--json OUT]

Each mutant replaces one exact snippet of one file (a sign, an off-by-one border, swapped
arguments, a wrong constant) in a copy of ``src/``; the tests named for it then run on that copy
(``PYTHONPATH`` puts it first) and must fail. The unmutated copy runs the same tests first and must
pass, so a mutant counts as caught only when the fault is what fails. The score is caught /
mutants; the script exits 1 when a mutant survives.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str  # under src/hybriddepth/
    original: str  # must occur exactly once in the file
    mutated: str
    tests: tuple[str, ...]  # pytest node ids or files, relative to the repository


GEOMETRY = ("tests/test_geometry.py", "tests/losses/test_photometric.py")
LOSSES = ("tests/losses/test_photometric.py",)
METRICS = ("tests/eval/test_metrics.py", "tests/eval/test_protocol.py")
MATCHING = ("tests/models/test_matching.py",)
VFI = ("tests/models/test_ifrnet.py", "tests/models/test_vfi_fusion.py")
AFFINE = ("tests/test_affine_views.py",)
LSS = ("tests/bev/test_lss.py",)
CENTERHEAD = ("tests/bev/test_centerhead.py",)
BEV_DATA = ("tests/bev/test_bev_data.py",)

MUTANTS = (
    Mutant(
        "bev_pool: x and y swapped in the voxel index",
        "bev/lss.py",
        "flat = ((sample * nz + iz) * ny + iy) * nx + ix",
        "flat = ((sample * nz + iz) * nx + ix) * ny + iy",
        LSS,
    ),
    Mutant(
        "lift: the image augmentation's translation added",
        "bev/lss.py",
        "points = frustum - post_translation",
        "points = frustum + post_translation",
        LSS,
    ),
    Mutant(
        "centerhead: sin and cos of the yaw swapped when decoding",
        "bev/centerhead.py",
        "yaw = torch.atan2(c[:, 6], c[:, 7])",
        "yaw = torch.atan2(c[:, 7], c[:, 6])",
        CENTERHEAD,
    ),
    Mutant(
        "centerhead: the focal loss's negatives weighted by alpha",
        "bev/centerhead.py",
        "* (1 - target).pow(gamma) *",
        "* (1 - target).pow(alpha) *",
        CENTERHEAD,
    ),
    Mutant(
        "bev data: PIL's pixel-corner coordinates taken as centres",
        "bev/data.py",
        "coefficients = (shift @ inverse @ np.linalg.inv(shift))[:2].ravel()",
        "coefficients = inverse[:2].ravel()",
        BEV_DATA,
    ),
    Mutant(
        "affine view: the zoom about the pixel corner",
        "affine_views.py",
        "[[r, 0, (r - 1) / 2], [0, r, (r - 1) / 2], [0, 0, 1]]",
        "[[r, 0, 0], [0, r, 0], [0, 0, 1]]",
        AFFINE,
    ),
    Mutant(
        "affine view: clockwise rotation",
        "affine_views.py",
        "[[c, s, cx - c * cx - s * cy], [-s, c, cy + s * cx - c * cy], [0, 0, 1]]",
        "[[c, -s, cx - c * cx + s * cy], [s, c, cy - s * cx - c * cy], [0, 0, 1]]",
        AFFINE,
    ),
    Mutant(
        "affine view: the camera transform without the zoom's depth",
        "affine_views.py",
        "return torch.linalg.inv(k) @ matrices @ k / ratios.to(matrices.dtype).reshape(-1, 1, 1)",
        "return torch.linalg.inv(k) @ matrices @ k",
        AFFINE,
    ),
    Mutant(
        "conjugated pose: translation left in the frame's coordinates",
        "affine_views.py",
        "out[:, :3, 3:] = C @ T[:, :3, 3:]",
        "out[:, :3, 3:] = T[:, :3, 3:]",
        AFFINE,
    ),
    Mutant(
        "VFI fusion: neighbours blended by the wrong weight",
        "models/vfi_fusion.py",
        "blend = weight * sides[0] + (1 - weight) * sides[1]",
        "blend = (1 - weight) * sides[0] + weight * sides[1]",
        VFI,
    ),
    Mutant(
        "VFI fusion: a flow resized with the other axis's factor",
        "models/vfi_fusion.py",
        "[size[1] / width, size[0] / height]",
        "[size[0] / height, size[1] / width]",
        VFI,
    ),
    Mutant(
        "flow embedding: cosine before sine",
        "models/vfi_fusion.py",
        "parts += [torch.sin(flow * 2.0**k), torch.cos(flow * 2.0**k)]",
        "parts += [torch.cos(flow * 2.0**k), torch.sin(flow * 2.0**k)]",
        VFI,
    ),
    Mutant(
        "depth consistency: beta's sign",
        "losses/consistency.py",
        "return (squares - beta * mean**2).mean()",
        "return (squares + beta * mean**2).mean()",
        ("tests/losses/test_consistency.py",),
    ),
    Mutant(
        "flow_warp: flow sign",
        "geometry.py",
        "[:2].reshape(1, 2, height, width) + flow",
        "[:2].reshape(1, 2, height, width) - flow",
        VFI,
    ),
    Mutant(
        "flow_warp: zero padding instead of the border",
        "geometry.py",
        'align_corners=True, padding_mode="border")',
        'align_corners=True, padding_mode="zeros")',
        VFI,
    ),
    Mutant(
        "IFRNet: flow scaled by the other axis's factor",
        "models/ifrnet.py",
        "[width / inner_w, height / inner_h]",
        "[height / inner_h, width / inner_w]",
        VFI,
    ),
    Mutant(
        "IFRNet: merge mask on the wrong frame",
        "models/ifrnet.py",
        "mask * flow_warp(img0, flow0) + (1 - mask) * flow_warp(img1, flow1)",
        "(1 - mask) * flow_warp(img0, flow0) + mask * flow_warp(img1, flow1)",
        VFI,
    ),
    Mutant(
        "census: gradients into the target",
        "losses/vfi.py",
        "neighbourhood_transform(target.mean(dim=1, keepdim=True), patch).detach()",
        "neighbourhood_transform(target.mean(dim=1, keepdim=True), patch)",
        VFI,
    ),
    Mutant(
        "VFI losses: one border row too many in the mean",
        "losses/vfi.py",
        "pad : x.shape[-2] - pad,",
        "pad : x.shape[-2] - pad + 1,",
        VFI,
    ),
    Mutant(
        "project: grid offset sign",
        "geometry.py",
        "return pixels / size * 2.0 - 1.0",
        "return pixels / size * 2.0 + 1.0",
        GEOMETRY,
    ),
    Mutant(
        "backproject: transposed inverse intrinsics",
        "geometry.py",
        "rays = inv_K[:, :3, :3] @ _pixel_coordinates",
        "rays = inv_K[:, :3, :3].transpose(1, 2) @ _pixel_coordinates",
        GEOMETRY,
    ),
    Mutant(
        "disp_to_depth: depth range swapped",
        "geometry.py",
        "scaled_disp = min_disp + (max_disp - min_disp) * disp",
        "scaled_disp = max_disp + (min_disp - max_disp) * disp",
        GEOMETRY,
    ),
    Mutant(
        "inverted pose: translation sign",
        "geometry.py",
        "return rotation.transpose(1, 2) @ translation_matrix(-translation)",
        "return rotation.transpose(1, 2) @ translation_matrix(translation)",
        GEOMETRY,
    ),
    Mutant(
        "warp: zero padding instead of the border",
        "geometry.py",
        'padding_mode="border", align_corners=True)',
        'padding_mode="zeros", align_corners=True)',
        GEOMETRY,
    ),
    Mutant(
        "warp: target and source swapped in project",
        "geometry.py",
        "grid = project(backproject(depth, camera.inv_K), camera.K, T, height, width)",
        "grid = project(backproject(depth, camera.inv_K), camera.K, torch.linalg.inv(T), height, width)",
        GEOMETRY,
    ),
    Mutant(
        "warp: the result rolled by 3 pixels",
        "geometry.py",
        'return F.grid_sample(source, grid, padding_mode="border", align_corners=True)',
        'return F.grid_sample(source, grid, padding_mode="border", align_corners=True).roll(3, -1)',
        GEOMETRY,
    ),
    Mutant(
        "photometric error: SSIM and L1 weights swapped",
        "losses/photometric.py",
        "return alpha * structural + (1 - alpha) * l1",
        "return (1 - alpha) * structural + alpha * l1",
        LOSSES,
    ),
    Mutant(
        "SSIM: C2 constant off by a square",
        "losses/photometric.py",
        "_SSIM_C2 = 0.03**2",
        "_SSIM_C2 = 0.03",
        LOSSES,
    ),
    Mutant(
        "smoothness: differences two pixels apart",
        "losses/photometric.py",
        "return (x[..., :, :-1] - x[..., :, 1:]).abs(), (x[..., :-1, :] - x[..., 1:, :]).abs()",
        "return (x[..., :, :-2] - x[..., :, 2:]).abs(), (x[..., :-1, :] - x[..., 1:, :]).abs()",
        LOSSES,
    ),
    Mutant(
        "auto-mask: the identity error left out of the minimum",
        "losses/photometric.py",
        "combined = torch.cat([identity + noise * _TIE_BREAK_STD, reprojection], dim=1)",
        "combined = torch.cat([identity + 1e3, reprojection], dim=1)",
        LOSSES,
    ),
    Mutant(
        "abs_rel divided by the prediction",
        "eval/metrics.py",
        '"abs_rel": float(np.mean(np.abs(diff) / g)),',
        '"abs_rel": float(np.mean(np.abs(diff) / p)),',
        METRICS,
    ),
    Mutant(
        "a2 threshold off by one power",
        "eval/metrics.py",
        '"a2": float(np.mean(ratio < 1.25**2)),',
        '"a2": float(np.mean(ratio < 1.25**3)),',
        METRICS,
    ),
    Mutant(
        "median scaling ratio inverted",
        "eval/protocol.py",
        "ratio = float(np.median(gt) / np.median(pred))",
        "ratio = float(np.median(pred) / np.median(gt))",
        METRICS,
    ),
    Mutant(
        "Garg crop: one row short",
        "eval/protocol.py",
        "crop[top:bottom, left:right] = True",
        "crop[top + 1 : bottom, left:right] = True",
        METRICS,
    ),
    Mutant(
        "cost volume: inner border one pixel narrower",
        "models/matching.py",
        "inner[edge:-edge, edge:-edge] = 1.0",
        "inner[edge + 1 : -edge, edge:-edge] = 1.0",
        MATCHING,
    ),
    Mutant(
        "cost volume: the highest cost taken for the lowest",
        "models/matching.py",
        "return bins.to(cost.device)[costs.argmin(1)]",
        "return bins.to(cost.device)[costs.argmax(1)]",
        MATCHING,
    ),
    Mutant(
        "motion mask: 50% instead of 100%",
        "models/matching.py",
        "return ((matching_depth - teacher_depth) / teacher_depth < 1.0) & (",
        "return ((matching_depth - teacher_depth) / teacher_depth < 0.5) & (",
        MATCHING,
    ),
)


def run_tests(src: Path, tests: tuple[str, ...]) -> tuple[bool, float]:
    """Whether ``tests`` pass with ``src`` as the package source, and how long they took."""
    env = {**os.environ, "PYTHONPATH": str(src), "HF_HUB_OFFLINE": "1"}
    command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    return done.returncode == 0, time.perf_counter() - start


def check(mutant: Mutant, workdir: Path) -> dict:
    src = workdir / "src"
    shutil.rmtree(src, ignore_errors=True)
    shutil.copytree(ROOT / "src", src, ignore=shutil.ignore_patterns("*.egg-info", "__pycache__"))
    target = src / "hybriddepth" / mutant.file
    text = target.read_text()
    count = text.count(mutant.original)
    if count != 1:
        raise SystemExit(f"{mutant.name}: the snippet occurs {count} times in {mutant.file}")
    baseline, _ = run_tests(src, mutant.tests)
    if not baseline:
        raise SystemExit(f"{mutant.name}: {mutant.tests} fail without the mutation")
    target.write_text(text.replace(mutant.original, mutant.mutated))
    passed, seconds = run_tests(src, mutant.tests)
    return {"mutant": mutant.name, "file": mutant.file, "caught": not passed, "seconds": seconds}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", help="names (substrings) of the mutants to run")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    chosen = [m for m in MUTANTS if not args.only or any(o in m.name for o in args.only)]
    results = []
    with tempfile.TemporaryDirectory(prefix="mutants-") as workdir:
        for mutant in chosen:
            result = check(mutant, Path(workdir))
            results.append(result)
            verdict = "caught" if result["caught"] else "SURVIVED"
            print(f"{verdict:8}  {mutant.file:24}  {mutant.name}  ({result['seconds']:.0f} s)")
    caught = sum(r["caught"] for r in results)
    print(f"score: {caught}/{len(results)} mutants caught")
    if args.json:
        args.json.write_text(json.dumps({"caught": caught, "mutants": results}, indent=2) + "\n")
    return 0 if caught == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
