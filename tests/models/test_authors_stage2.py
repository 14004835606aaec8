"""The authors' stage-2 network (Hybrid-depth, ICCV 2025; their code at ``ad69791``) against the
named options that reproduce it.

Every expected value is computed here, independently of the code under test: from the facts in
``authors-stage2-facts.md`` (cited as §n), from the authors' code (cited as file:line, paths in
their repository) or from a closed form. Only the module's own weights and the towers' own
outputs are taken from the nets.
"""

import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from hybriddepth.geometry import PinholeCamera
from hybriddepth.models import create_depth_net, create_pose_net
from hybriddepth.models.dpt_head import DepthAnythingHead
from hybriddepth.models.towers import DinoTower

# The authors' released key lists (name, dtype, shape per line; tests/fixtures/README.md).
AUTHORS_KEYS = Path(__file__).parents[1] / "fixtures" / "authors_keys"

# The authors' stage-2 set up (README evaluation command, §2-§6), as hybrid-net options.
AUTHORS = dict(
    fusion="authors",
    clip_resize="nearest",
    align="concat",
    align_scale=100.0,
    text_norm="frobenius",
    clip_normalisation="none",
    dino_normalisation="none",
    text_trainable="authors",
    dino_trainable="last_block",
    dino_norm=True,
    decoder="authors",
)

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _images(b=1, h=224, w=672, c=3, seed=0):
    return torch.rand(b, c, h, w, generator=torch.Generator().manual_seed(seed))


def _close(got, expected, tol=1e-5):
    torch.testing.assert_close(got, expected, rtol=tol, atol=tol)


def _differs(got, expected, tol=1e-3):
    return got.shape != expected.shape or float((got - expected).detach().abs().max()) > tol


def _legacy_nearest(x, size):
    """PyTorch's legacy 'nearest' resize by index arithmetic: src = floor(dst * in / out)."""
    (h_in, w_in), (h, w) = x.shape[-2:], size
    rows = torch.tensor([(i * h_in) // h for i in range(h)])
    cols = torch.tensor([(j * w_in) // w for j in range(w)])
    return x[..., rows[:, None], cols[None, :]]


def _text_features(net):
    """E (N, D): the prompt features with unit rows, computed from the text tower in the test."""
    p = net.prompts
    e = p.text.encode_with_tokens(p.token_ids, p.placeholder, p.tokens)
    return e / e.norm(dim=-1, keepdim=True)


def _cosines(f, e):
    """(B, D, h, w) levels against unit rows e (N, D) -> (B, N, h, w) cosines, the authors' way
    (depthclip_decoder.py:66-70): tokens (B, hw, D), unit rows, matrix product, back to a grid."""
    b, d, h, w = f.shape
    tokens = f.reshape(b, d, h * w).permute(0, 2, 1)
    tokens = tokens / tokens.norm(dim=-1, keepdim=True)
    return (tokens @ e.T).permute(0, 2, 1).reshape(b, e.shape[0], h, w)


def _align_run(net, x):
    """One forward of ``net`` on ``x``: the levels the decoder was given, the fused levels and
    the text features, for ALIGN to be recomputed from them."""
    seen = []
    handle = net.decoder.register_forward_pre_hook(lambda module, args: seen.append(args[0]))
    with torch.no_grad():
        net(x)
        fused = net.encoder(x)
        e = _text_features(net)
    handle.remove()
    return seen[0], fused, e


# --- 1. fusion ---------------------------------------------------------------------------------


def test_authors_fusion_is_dino_then_projected_nearest_clip():
    """The authors fuse level k as cat([DINO_k, clip_align_conv[k](F.interpolate(CLIP_k, (16,
    48)))]) (Stage2/networks/dino_clip_encoder.py:205-216): the default legacy 'nearest' resize
    (src = floor(dst * in / out)), then Identity for level 0 and a 1x1 conv for levels 1-3
    (:57-63), DINO first (§3 "Fusion"). Train mode: BatchNorm on batch statistics keeps the
    random CLIP's maps O(1) (with fresh running statistics they shrink stage by stage)."""
    torch.manual_seed(0)
    net = create_depth_net("hybrid_tiny", fusion="authors", clip_resize="nearest").train()
    x = _images()
    with torch.no_grad():
        levels = net.encoder(x)
        clip, dino = net.encoder.clip(x), net.encoder.dino(x)
    assert [tuple(c.shape[-2:]) for c in clip] == [(56, 168), (28, 84), (14, 42), (7, 21)]
    assert all(tuple(d.shape[-2:]) == (16, 48) for d in dino)
    text_dim = net.prompts.text.embed_dim
    convs = net.encoder.clip_proj
    assert isinstance(convs[0], torch.nn.Identity)
    for k in (1, 2, 3):  # 1x1 from CLIP's channels to what DINO leaves of D
        assert tuple(convs[k].weight.shape) == (text_dim - dino[k].shape[1], clip[k].shape[1], 1, 1)
    expected, swapped, bilinear = [], [], []
    for k, (c, d) in enumerate(zip(clip, dino, strict=True)):

        def project(t, k=k):
            return t if k == 0 else F.conv2d(t, convs[k].weight, convs[k].bias)

        near = project(_legacy_nearest(c, (16, 48)))
        expected.append(torch.cat([d, near], dim=1))
        swapped.append(torch.cat([near, d], dim=1))
        smooth = F.interpolate(c, size=(16, 48), mode="bilinear", align_corners=False)
        bilinear.append(torch.cat([d, project(smooth)], dim=1))
    for k, level in enumerate(levels):
        assert level.shape == (1, text_dim, 16, 48)
        _close(level, expected[k])
        assert _differs(level, swapped[k]) and _differs(level, bilinear[k]), k
    assert expected[0].shape[1] == dino[0].shape[1] + clip[0].shape[1]  # level 0 unprojected


# --- 2. ALIGN ----------------------------------------------------------------------------------


def test_authors_align_concatenates_frobenius_scaled_logits_before_the_features():
    """ALIGN as the authors run it (Stage2/networks/depthclip_decoder.py:61-72): f / ||f|| per
    pixel, logits = 100 * f @ T with T = (E / ||E||_row / ||E||_F)^T
    (dino_clip_encoder.py:194-197), the decoder reading cat([logits, fused]) (:72): so the
    logits are 100 / sqrt(N) * cos (§4)."""
    torch.manual_seed(0)
    net = create_depth_net("hybrid_tiny", **AUTHORS).eval()
    n = net.prompts.tokens.shape[0]
    decoded, fused, e = _align_run(net, _images(h=56, w=168))
    t = (e / e.norm()).T  # (D, N), every column of norm 1 / sqrt(N)
    _close(t.norm(dim=0), torch.full((n,), 1 / math.sqrt(n)))
    for got, f in zip(decoded, fused, strict=True):
        assert got.shape == (1, n + f.shape[1], *f.shape[-2:])
        b, d, h, w = f.shape
        tokens = f.reshape(b, d, h * w).permute(0, 2, 1)
        tokens = tokens / tokens.norm(dim=-1, keepdim=True)
        logits = (100.0 * tokens @ t).permute(0, 2, 1).reshape(b, n, h, w)
        _close(got, torch.cat([logits, f], dim=1))
        assert torch.equal(got[:, n:], f)  # [logits, f]: the features last, untouched
        scale = 100.0 / math.sqrt(n)  # 25 for the tiny net's 16 tokens (6.25 for N = 256)
        _close(got[:, :n], scale * _cosines(f, e))
        assert float(got[:, :n].abs().max()) <= scale + 1e-4
        assert _differs(got, torch.cat([f, logits], dim=1))  # the order matters
        assert _differs(got[:, :n], 100.0 * _cosines(f, e))  # so does the Frobenius division


def test_paper_align_replaces_the_features_by_cosines_over_the_temperature():
    """The paper: the decoder sees f_d = <f / |f|, g_j> / 0.07 alone (CLIP's temperature), g with
    unit rows (text_norm="row"), not the authors' [logits, f]."""
    torch.manual_seed(0)
    net = create_depth_net("hybrid_tiny").eval()
    n = net.prompts.tokens.shape[0]
    decoded, fused, e = _align_run(net, _images(h=64, w=96))
    for got, f in zip(decoded, fused, strict=True):
        assert got.shape == (1, n, *f.shape[-2:])
        _close(got, _cosines(f, e) / 0.07)
        assert float(got.abs().max()) <= 1 / 0.07 + 1e-4


# --- 3. the DPT head ---------------------------------------------------------------------------


def _conv(x, m, stride=1, padding=0):
    return F.conv2d(x, m.weight, m.bias, stride=stride, padding=padding)


def _residual(x, unit):
    """x + conv2(relu(conv1(relu(x)))), 3x3 with bias (Stage2/networks/blocks.py:69-92)."""
    return x + _conv(F.relu(_conv(F.relu(x), unit.conv1, padding=1)), unit.conv2, padding=1)


def _fusion(block, path, skip=None, size=None, align_corners=True):
    """(path [+ RCU1(skip)]) -> RCU2 -> bilinear to size (x2 without) -> 1x1 (blocks.py:126-151)."""
    if skip is not None:
        path = path + _residual(skip, block.resConfUnit1)
    path = _residual(path, block.resConfUnit2)
    resize = {"size": size} if size is not None else {"scale_factor": 2}
    path = F.interpolate(path, **resize, mode="bilinear", align_corners=align_corners)
    return _conv(path, block.out_conv)


def _reference_head(head, levels, size, upsampling=16, align_corners=True, final_corners=True):
    """The authors' DPTHead forward and output (§5-§6; dpt.py:111-144, depthclip_decoder.py:79-81)
    on the module's weights."""
    s = head.scratch
    x = [_conv(v, head.projects[k]) for k, v in enumerate(levels)]
    r0, r1, r3 = head.resize_layers[0], head.resize_layers[1], head.resize_layers[3]
    x[0] = F.conv_transpose2d(x[0], r0.weight, r0.bias, stride=4)
    x[1] = F.conv_transpose2d(x[1], r1.weight, r1.bias, stride=2)
    x[3] = _conv(x[3], r3, stride=2, padding=1)  # x[2]: identity
    rn = [getattr(s, f"layer{k + 1}_rn") for k in range(4)]
    assert all(m.bias is None for m in rn)
    layer = [F.conv2d(v, m.weight, padding=1) for v, m in zip(x, rn, strict=True)]
    path = _fusion(s.refinenet4, layer[3], None, layer[2].shape[-2:], align_corners)
    path = _fusion(s.refinenet3, path, layer[2], layer[1].shape[-2:], align_corners)
    path = _fusion(s.refinenet2, path, layer[1], layer[0].shape[-2:], align_corners)
    path = _fusion(s.refinenet1, path, layer[0], None, align_corners)
    out = _conv(path, s.output_conv1, padding=1)
    h, w = levels[0].shape[-2:]
    out = F.interpolate(out, (h * upsampling, w * upsampling), mode="bilinear", align_corners=True)
    out = F.relu(_conv(out, s.output_conv2[0], padding=1))
    out = F.relu(_conv(out, s.output_conv2[2]))
    out = F.interpolate(out, size=size, mode="bilinear", align_corners=final_corners)
    return F.relu(out)


def _first_output(module, run):
    """What ``module`` returns when ``run()`` runs (a forward hook)."""
    seen = []
    handle = module.register_forward_hook(lambda m, args, out: seen.append(out.detach()))
    run()
    handle.remove()
    return seen[0]


def test_depth_anything_head_is_the_authors_dpt_head():
    """The authors' decoder (§5-§6): Depth-Anything's DPTHead (Stage2/networks/dpt.py:22-144,
    blocks.py), fusion bilinear with align_corners=True (dpt.py:17), output_conv1 upsampled to
    16 x the patch grid (dpt.py:141, not DPT's 14), then bilinear align_corners=True to the input
    size and a ReLU (depthclip_decoder.py:80-81): one disparity at scale 0."""
    torch.manual_seed(0)
    channels = 24
    head = DepthAnythingHead([channels] * 4, features=16, projections=(16, 32, 64, 64)).eval()
    levels = [torch.randn(1, channels, 16, 48) for _ in range(4)]
    last = head.scratch.output_conv2[2]
    with torch.no_grad():  # a live head with half its pixels cut by the ReLUs
        last.bias.zero_()
        before_relu = _first_output(last, lambda: head(levels, (224, 672)))
        last.bias.fill_(-float(before_relu.median()))
        out = head(levels, (224, 672))
        expected = _reference_head(head, levels, (224, 672))
        x14 = _reference_head(head, levels, (224, 672), upsampling=14)
        corners = _reference_head(head, levels, (224, 672), align_corners=False)
        final = _reference_head(head, levels, (224, 672), final_corners=False)
    assert sorted(out) == [0] and out[0].shape == (1, 1, 224, 672)
    disp = out[0]
    assert float(disp.min()) >= 0
    assert 0.2 < float((disp > 0).float().mean()) < 0.8, "the ReLUs must matter both ways"
    scale = float(expected.abs().max())
    _close(disp, expected, tol=1e-5 * max(1.0, scale))
    for variant in (x14, corners, final):
        assert _differs(disp, variant, tol=1e-3 * scale)
    assert head.num_scales == 1


# --- 4. key names ------------------------------------------------------------------------------


def _authors_depth_head_shapes(in_channels=1280, features=256, widths=(256, 512, 1024, 1024)):
    """Every key of the authors' depth.pth (``depth_head.`` stripped) and its shape, as their
    DPTHead builds it (dpt.py:29-109, blocks.py:4-34 and :99-120; §1): five projections (the
    fifth 512 -> 1024, unused), resize layers 0/1 (transposed, weight (in, out, k, k)) and 3,
    bias-free layer{k}_rn, four fusion blocks with two residual units each, the output convs."""
    keys = {}

    def conv(name, out, inp, k, bias=True):
        keys[f"{name}.weight"] = (out, inp, k, k)
        if bias:
            keys[f"{name}.bias"] = (out,)

    for k, w in enumerate(widths):
        conv(f"projects.{k}", w, in_channels, 1)
    conv("projects.4", 1024, 512, 1)
    conv("resize_layers.0", widths[0], widths[0], 4)
    conv("resize_layers.1", widths[1], widths[1], 2)
    conv("resize_layers.3", widths[3], widths[3], 3)
    for k, w in enumerate(widths):
        conv(f"scratch.layer{k + 1}_rn", features, w, 3, bias=False)
    for k in range(1, 5):
        conv(f"scratch.refinenet{k}.out_conv", features, features, 1)
        for unit in (1, 2):
            for c in (1, 2):
                conv(f"scratch.refinenet{k}.resConfUnit{unit}.conv{c}", features, features, 3)
    conv("scratch.output_conv1", features // 2, features, 3)
    conv("scratch.output_conv2.0", 32, features // 2, 3)
    conv("scratch.output_conv2.2", 1, 32, 1)
    return keys


def _read_keys(name):
    """{key: (dtype, shape)} of the tensors in one of the authors' key lists: lines
    'key<TAB>dtype<TAB>(d0, d1)', and 'key<TAB>int<TAB>224' for the non-tensor entries (left out)."""
    entries = {}
    for line in (AUTHORS_KEYS / name).read_text().splitlines():
        key, dtype, shape = line.split("\t")
        if shape.startswith("("):
            dims = shape.strip("()").replace(" ", "").split(",")
            entries[key] = (dtype, tuple(int(d) for d in dims if d))
    return entries


def test_full_size_head_has_the_authors_depth_keys():
    """A full-size head's state dict has exactly the keys and shapes of the authors' depth.pth
    (``depth_head.`` stripped) but the two parts their forward never runs: ``projects.4`` and
    ``scratch.refinenet4.resConfUnit1`` (§1; dpt.py:39-45 builds the first, dpt.py:135 never
    passes refinenet4 a skip). Checked against their key list."""
    expected = _authors_depth_head_shapes()
    listed = _read_keys("depth.pth.keys.txt")
    assert all(k.startswith("depth_head.") and d == "float32" for k, (d, _) in listed.items())
    assert {k.removeprefix("depth_head."): s for k, (_, s) in listed.items()} == expected
    unused = ("projects.4.", "scratch.refinenet4.resConfUnit1.")
    expected = {k: s for k, s in expected.items() if not k.startswith(unused)}
    assert len(expected) == 66 - 2 - 4
    head = DepthAnythingHead([1280] * 4)
    state = head.state_dict()
    assert {k: tuple(v.shape) for k, v in state.items()} == expected
    assert all(v.dtype == torch.float32 for v in state.values())


# --- 5. the DINOv2 tower -----------------------------------------------------------------------


def _tiny_tower(**options):
    torch.manual_seed(0)
    return DinoTower(embed_dim=32, depth=4, num_heads=2, indices=(0, 1, 2, 3), **options).eval()


def _dinov2_position_embedding(pos_embed, height, width):
    """DINOv2's resampling (dinov2/dinov2/models/vision_transformer.py:223-255; §3): the class
    entry as it is; the 37 x 37 grid bicubic by scale_factor (grid + 0.1) / 37, no antialias."""
    side = math.isqrt(pos_embed.shape[1] - 1)
    channels = pos_embed.shape[-1]
    grid = pos_embed[:, 1:].reshape(1, side, side, channels).permute(0, 3, 1, 2)
    grid = F.interpolate(
        grid,
        scale_factor=((height + 0.1) / side, (width + 0.1) / side),
        mode="bicubic",
        antialias=False,
    )
    assert grid.shape[-2:] == (height, width)
    grid = grid.permute(0, 2, 3, 1).reshape(1, height * width, channels)
    return torch.cat([pos_embed[:, :1], grid], dim=1)


@pytest.mark.parametrize("norm", [True, False])
def test_dino_tower_is_timms_dinov2_with_dinov2s_position_embedding(norm, monkeypatch):
    """The authors read DINOv2's blocks 2/5/8/11 through its final LayerNorm
    (``get_intermediate_layers(norm=True)``, dinov2/dinov2/models/vision_transformer.py:367-390;
    §3): at the native 518 x 518 (37 x 37, no resampling) the tower is timm's own
    forward_intermediates on the normalised input, with the norm or without. On another grid the
    position embedding is resampled by DINOv2's rule (vision_transformer.py:223-255), not by
    timm's (size=(h, w), antialias=True)."""
    tower = _tiny_tower(norm=norm)
    model = tower.model
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)

    def timm_maps(images, with_norm):
        return model.forward_intermediates(
            (images - mean) / std,
            indices=[0, 1, 2, 3],
            norm=with_norm,
            output_fmt="NCHW",
            intermediates_only=True,
        )

    x = _images(h=518, w=518)
    with torch.no_grad():
        got, expected, other = tower(x), timm_maps(x, norm), timm_maps(x, not norm)
    assert len(got) == 4
    for g, e, o in zip(got, expected, other, strict=True):
        assert g.shape == (1, 32, 37, 37)
        _close(g, e)
        if norm:  # the final norm is kept with norm=True (and pruned otherwise)
            assert _differs(g, o)

    pos = model.pos_embed.detach()
    with torch.no_grad():
        rule = _dinov2_position_embedding(pos, 16, 48)
        resampled = tower.position_embedding(16, 48)
        timm_rule = torch.cat(
            [
                pos[:, :1],
                F.interpolate(
                    pos[:, 1:].reshape(1, 37, 37, 32).permute(0, 3, 1, 2),
                    size=(16, 48),
                    mode="bicubic",
                    antialias=True,
                )
                .permute(0, 2, 3, 1)
                .reshape(1, 16 * 48, 32),
            ],
            dim=1,
        )
    assert resampled.shape == (1, 1 + 16 * 48, 32)
    assert torch.equal(resampled[:, 0], pos[:, 0])
    _close(resampled, rule, tol=1e-6)
    assert _differs(resampled, timm_rule, tol=1e-4)

    # and the forward uses it: timm's forward on the 224 x 672 input (16 x 48 tokens) with its
    # resampling swapped for DINOv2's rule
    import timm.models.vision_transformer as vit

    monkeypatch.setattr(
        vit,
        "resample_abs_pos_embed",
        lambda p, new_size, **_: _dinov2_position_embedding(p, *new_size),
    )
    x = _images()
    with torch.no_grad():
        got, expected = tower(x), timm_maps(x, norm)
    for g, e in zip(got, expected, strict=True):
        assert g.shape == (1, 32, 16, 48)
        _close(g, e)


# --- 6. trainable sets -------------------------------------------------------------------------


def _trainable(net, prefix):
    return {
        n.removeprefix(prefix)
        for n, p in net.named_parameters()
        if n.startswith(prefix) and p.requires_grad
    }


def _names(net, prefix):
    return {n.removeprefix(prefix) for n, _ in net.named_parameters() if n.startswith(prefix)}


def test_dino_trainable_sets():
    """The authors' stage 2 trains DINOv2's last block only: ``dinov2.blocks.11`` (trainer.py:
    114-118; §10), not the final norm, patch embedding, position embedding or class token; their
    stage 1 and ManyDepth freeze it ("none"; kept in eval mode then). The paper trains it all."""
    dino = "encoder.dino.model."
    torch.manual_seed(0)
    net = create_depth_net("hybrid_tiny", dino_trainable="last_block")
    last = len(net.encoder.dino.model.blocks) - 1
    assert last == 3  # the tiny tower's 4 blocks, all tapped
    names = _names(net, dino)
    block = {n for n in names if n.startswith(f"blocks.{last}.")}
    assert block and {"norm.weight", "pos_embed", "cls_token"} <= names
    assert _trainable(net, dino) == block
    assert _trainable(net, "encoder.clip.") == _names(net, "encoder.clip.")  # untouched

    net = create_depth_net("hybrid_tiny", dino_trainable="none").train()
    assert _trainable(net, dino) == set()
    assert not any(m.training for m in net.encoder.dino.modules())
    assert net.decoder.training and net.encoder.clip.training

    net = create_depth_net("hybrid_tiny", dino_trainable="all").train()
    assert _trainable(net, dino) == names and net.encoder.dino.training


def test_text_trainable_sets():
    """The authors train every ``clip.*`` but ``clip.transformer.*`` (trainer.py:108-113; §10):
    of the text side, the token and positional embeddings, ``ln_final`` and ``text_projection``
    ("authors"); their ManyDepth all of it ("all"); the paper none of it. The depth tokens always
    train."""
    text = "prompts.text."
    authors = {
        "token_embedding.weight",
        "positional_embedding",
        "ln_final.weight",
        "ln_final.bias",
        "text_projection",
    }
    for mode, expected in (("authors", authors), ("all", None), ("none", set())):
        torch.manual_seed(0)
        net = create_depth_net("hybrid_tiny", text_trainable=mode)
        names = _names(net, text)
        assert authors < names and any(n.startswith("transformer.") for n in names)
        assert _trainable(net, text) == (names if expected is None else expected), mode
        assert net.prompts.tokens.requires_grad


def test_every_trainable_parameter_of_the_authors_net_gets_a_gradient():
    """One backward of a training forward of the authors' set up reaches every parameter that
    trains (a random ReLU head is dead for about half of the seeds: a live one is chosen)."""
    x = _images(b=2, h=56, w=168)
    for seed in range(8):
        torch.manual_seed(seed)
        net = create_depth_net("hybrid_tiny", **AUTHORS).train()
        out = net(x)
        if float(out[0].detach().max()) > 0:
            break
    else:
        pytest.fail("no seed in 0..7 gives a live head")
    assert sorted(out) == [0] and out[0].shape == (2, 1, 56, 168)
    out[0].mean().backward()
    trainable = {n: p for n, p in net.named_parameters() if p.requires_grad}
    missing = [
        n for n, p in trainable.items() if p.grad is None or not torch.isfinite(p.grad).all()
    ]
    assert not missing, missing
    for name in (
        "prompts.tokens",
        "prompts.text.token_embedding.weight",
        "prompts.text.text_projection",
        "encoder.dino.model.blocks.3.attn.qkv.weight",
        "encoder.clip_proj.3.weight",
        "encoder.clip.conv1.weight",
    ):
        assert float(trainable[name].grad.abs().sum()) > 0, name
    assert not any(n.startswith("encoder.dino.model.blocks.2.") for n in trainable)


# --- 7. input normalisation --------------------------------------------------------------------


def _first_input(module, run):
    """What ``module`` is given when ``run()`` runs (a forward pre-hook)."""
    seen = []
    handle = module.register_forward_pre_hook(lambda m, args: seen.append(args[0].detach()))
    with torch.no_grad():
        run()
    handle.remove()
    return seen[0]


def _normalised(x, mean, std):
    return (x - torch.tensor(mean).view(1, -1, 1, 1)) / torch.tensor(std).view(1, -1, 1, 1)


@pytest.mark.parametrize(
    ("clip_mode", "dino_mode"), [("clip", "imagenet"), ("imagenet", "none"), ("none", "clip")]
)
def test_towers_see_their_normalised_input(clip_mode, dino_mode):
    """Each tower sees (x - mean) / std with its option's constants: CLIP's own, ImageNet's (the
    authors' stage 1) or none at all (their stage 2 feeds raw [0, 1] images to both towers: §2,
    Stage2/datasets/mono_dataset.py:71 defines a normalisation that is never applied)."""
    constants = {
        "clip": (CLIP_MEAN, CLIP_STD),
        "imagenet": (IMAGENET_MEAN, IMAGENET_STD),
        "none": ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
    }
    torch.manual_seed(0)
    net = create_depth_net(
        "hybrid_tiny", clip_normalisation=clip_mode, dino_normalisation=dino_mode
    ).eval()
    x = _images(h=112, w=112)
    clip_in = _first_input(net.encoder.clip.conv1, lambda: net.encoder.clip(x))
    dino_in = _first_input(net.encoder.dino.model.patch_embed.proj, lambda: net.encoder.dino(x))
    _close(clip_in, _normalised(x, *constants[clip_mode]), tol=1e-6)
    _close(dino_in, _normalised(x, *constants[dino_mode]), tol=1e-6)
    if clip_mode == "none":
        assert torch.equal(clip_in, x)
    if dino_mode == "none":
        assert torch.equal(dino_in, x)


@pytest.mark.parametrize("mode", ["monodepth2", "none"])
def test_pose_net_sees_its_normalised_input(mode):
    """Monodepth2's pose net feeds (x - 0.45) / 0.225; the authors' stage 2 raw [0, 1] frames
    (the line is commented out: Stage2/networks/resnet_encoder.py:97; §2, §8)."""
    torch.manual_seed(0)
    net = create_pose_net("posenet_tiny", input_normalisation=mode).eval()
    pair = _images(h=64, w=96, c=6)
    seen = _first_input(net.encoder.body.conv1, lambda: net(pair))
    if mode == "none":
        assert torch.equal(seen, pair)
    else:
        _close(seen, (pair - 0.45) / 0.225, tol=1e-6)


# --- 8. folded form, multi-frame net -----------------------------------------------------------


def test_folded_authors_net_equals_the_training_form():
    """The text side is image-independent (§3: T is recomputed each forward from the tokens
    alone, §10: caching it is exact), so folding 100 * E / ||E||_F into a constant ALIGN weight
    changes nothing."""
    torch.manual_seed(0)
    net = create_depth_net("hybrid_tiny", **AUTHORS).eval()
    x = _images(h=56, w=168)
    with torch.no_grad():
        e = _text_features(net)
        trained = net(x)
        folded_net = net.for_inference()
        folded = folded_net(x)
    _close(folded_net.align_weight, 100.0 * e / e.norm(), tol=1e-6)
    assert not any(k.startswith("prompts.") for k in folded_net.state_dict())
    assert sorted(folded) == sorted(trained) == [0]
    assert torch.equal(folded[0], trained[0])


def test_multi_frame_net_with_the_authors_head():
    """The authors' head decodes scale 0 only (§6) and needs a patch grid the input tiles (x14),
    the matching a multiple of 32: ManyDepth w/ Hybrid-depth then takes multiples of
    lcm(32, 14) = 224 and runs with and without lookup frames."""
    options = dict(AUTHORS, dino_trainable="none", text_trainable="all")  # their ManyDepth's
    torch.manual_seed(0)
    net = create_depth_net("manydepth_hybrid_tiny", **options).eval()
    assert net.num_scales == 1 and net.input_multiple == 224
    images = _images(h=224, w=448)
    lookups = _images(h=224, w=448, seed=1)[:, None]
    K = torch.eye(4)
    K[0, 0], K[0, 2], K[1, 1], K[1, 2] = 0.58 * 112, 0.5 * 112, 1.92 * 56, 0.5 * 56
    K = K[None]
    pose = torch.eye(4)[None, None].clone()
    pose[..., 2, 3] = -0.3  # the camera moved forward
    with torch.no_grad():
        alone = net(images)
        moved = net(images, lookups, pose, PinholeCamera.from_K(K))
    for out in (alone, moved):
        assert sorted(out) == [0] and out[0].shape == (1, 1, 224, 448)
        assert torch.isfinite(out[0]).all() and float(out[0].min()) >= 0


# --- 9. full size ------------------------------------------------------------------------------


@pytest.mark.slow
def test_full_size_authors_net_at_224x672():
    """The authors' stage-2 net at full size (§1, §3-§6): 224 x 672 in, one disparity at scale 0;
    ``clip_align_conv.{1,2,3}`` 1x1 convs 512/1024/2048 -> 256 (dino_clip_encoder.py:57-63);
    the head's projections read 1024 fused + N = 256 logits = 1280 channels (§1, depth.pth)."""
    clip_align = {
        f"clip_align_conv.{k}.{p}": shape
        for k, c in ((1, 512), (2, 1024), (3, 2048))
        for p, shape in (("weight", (256, c, 1, 1)), ("bias", (256,)))
    }
    listed = _read_keys("encoder.pth.keys.txt")
    assert {k: s for k, (_, s) in listed.items() if k.startswith("clip_align_conv.")} == clip_align
    torch.manual_seed(0)
    net = create_depth_net("hybrid_rn50_vitb14", num_tokens=256, **AUTHORS).eval()
    projections = {
        f"clip_align_conv.{k}": tuple(v.shape)
        for k, v in net.encoder.clip_proj.state_dict().items()
    }
    assert projections == clip_align
    assert tuple(net.decoder.projects[0].weight.shape) == (256, 1280, 1, 1)
    with torch.no_grad():
        out = net(_images())
    assert sorted(out) == [0] and out[0].shape == (1, 1, 224, 672)
    assert torch.isfinite(out[0]).all() and float(out[0].min()) >= 0
