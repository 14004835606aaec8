"""The Hybrid-depth authors' released files imported: their stage-2 folder and their Lightning
stage-1 checkpoint, written here with random weights in the released layout (every key, dtype
and shape from the listings in tests/fixtures/authors_keys, the plain values saved with the
encoder, the objects a Lightning checkpoint pickles), and the archive reader on its own."""

from __future__ import annotations

import pathlib
import pickle
from collections import OrderedDict
from pathlib import Path

import pytest
import torch

from hybriddepth.checkpoint import DEPTH_FILE, POSE_FILE, load_network, load_stage1, read_card
from hybriddepth.errors import CheckpointError
from hybriddepth.inference import load_model
from hybriddepth.models import create_depth_net
from hybriddepth.models.weights import archive_state_dict
from hybriddepth.published import IMPORTED_FILE, import_weights

KEYS = Path(__file__).parents[1] / "fixtures" / "authors_keys"
DTYPES = {"float32": torch.float32, "int64": torch.int64}

# Where each of their tensors belongs in our net (their prefix -> ours), and what their forward
# never reads; written from the facts of their code, not from our importer.
STAGE2_PLACES = (
    ("dinov2.", "encoder.dino.model."),
    ("clip.visual.", "encoder.clip."),
    ("clip_align_conv.", "encoder.clip_proj."),
    ("clip.transformer.", "prompts.text.transformer."),
    ("clip.positional_embedding", "prompts.text.positional_embedding"),
    ("clip.text_projection", "prompts.text.text_projection"),
    ("clip.token_embedding.", "prompts.text.token_embedding."),
    ("clip.ln_final.", "prompts.text.ln_final."),
    ("depth_head.", "decoder."),
)
UNUSED = (
    "dinov2.mask_token",
    "clip.logit_scale",
    "clip.visual.attnpool.",
    "depth_head.projects.4.",
    "depth_head.scratch.refinenet4.resConfUnit1.",
)


def _listing(name: str) -> list[tuple[str, str, str]]:
    return [tuple(line.split("\t")) for line in (KEYS / name).read_text().splitlines() if line]


def _tensors(name: str, generator: torch.Generator) -> OrderedDict:
    """Random tensors of every listed key (a plain value where the listing has an int or bool)."""
    out = OrderedDict()
    for key, dtype, shape in _listing(name):
        if dtype in ("int", "bool"):
            out[key] = int(shape) if dtype == "int" else shape == "True"
            continue
        size = tuple(int(d) for d in shape.strip("()").split(",") if d.strip())
        if dtype == "int64":
            out[key] = torch.zeros(size, dtype=torch.int64)
        else:
            out[key] = torch.randn(size, generator=generator) * 0.02
            if key.endswith("running_var"):
                out[key] = out[key].abs() + 0.5
    return out


def _our_key(theirs: str) -> str | None:
    for prefix, ours in STAGE2_PLACES:
        if theirs.startswith(prefix):
            return ours + theirs[len(prefix) :]
    return None


@pytest.fixture(scope="module")
def stage2(tmp_path_factory) -> tuple[Path, Path, dict]:
    root = tmp_path_factory.mktemp("authors")
    folder, generator = root / "weights_6", torch.Generator().manual_seed(0)
    folder.mkdir()
    files = {}
    for name in ("encoder.pth", "depth.pth", "pose_encoder.pth", "pose.pth"):
        files[name] = _tensors(f"{name}.keys.txt", generator)
        torch.save(files[name], folder / name)
    import_weights("hybrid-depth-authors", folder, root / "run")
    return folder, root / "run", files


@pytest.mark.slow
def test_every_released_tensor_lands_where_their_forward_reads_it(stage2) -> None:
    _, run, files = stage2
    card = read_card(run / DEPTH_FILE)
    assert (card.name, card.options["num_tokens"], card.width, card.height) == (
        "hybrid_rn50_vitb14",
        256,
        672,
        224,
    )
    assert (card.options["decoder"], card.options["align"], card.scale) == (
        "authors",
        "concat",
        "relative",
    )
    from safetensors.torch import load_file

    ours = load_file(str(run / DEPTH_FILE))
    placed = set()
    for source in ("encoder.pth", "depth.pth"):
        for key, value in files[source].items():
            if not isinstance(value, torch.Tensor) or key.startswith(UNUSED):
                continue
            if key.startswith("extra_tkns_learnables_depth."):
                index = int(key.rsplit(".", 1)[1])
                torch.testing.assert_close(
                    ours["prompts.tokens"][index : index + 1], value, rtol=0, atol=0
                )
                continue
            target = _our_key(key)
            assert target is not None, key
            torch.testing.assert_close(ours[target], value, rtol=0, atol=0)
            placed.add(target)
    assert placed | {"prompts.tokens"} == set(ours)  # every tensor of our net came from their files
    report = (run / IMPORTED_FILE).read_text()
    for unused in ("dinov2.mask_token", "clip.logit_scale", "depth_head.projects.4.weight"):
        assert f"`depth net: {unused}`" in report
    pose, pose_card = load_network(run / POSE_FILE, "pose")
    assert pose_card.options == {"pretrained": False, "input_normalisation": "none"}
    torch.testing.assert_close(
        pose.state_dict()["decoder.net.6.weight"],
        files["pose.pth"]["net.3.weight"][:6],
        rtol=0,
        atol=0,
    )


@pytest.mark.slow
def test_the_imported_net_runs_at_their_input_size(stage2) -> None:
    _, run, _ = stage2
    model = load_model(run)
    with torch.no_grad():
        disp = model.disparity(
            torch.rand(1, 3, 224, 672, generator=torch.Generator().manual_seed(1))
        )
    assert disp.shape == (1, 1, 224, 672) and torch.isfinite(disp).all() and disp.min() >= 0


class _Hyperparameters:
    """Stands for the omegaconf DictConfig their checkpoint pickles: a class weights_only refuses."""

    def __init__(self):
        self.args = {"model": "depthclip"}


@pytest.mark.slow
def test_their_stage1_checkpoint_becomes_our_stage1_file(tmp_path) -> None:
    state = _tensors("stage1.ckpt.state_dict.keys.txt", torch.Generator().manual_seed(2))
    checkpoint = {
        "epoch": 9,
        "global_step": 100,
        "pytorch-lightning_version": "1.9.3",
        "state_dict": state,
        "hparams_name": "kwargs",
        "hyper_parameters": {"args": _Hyperparameters()},
        "optimizer_states": [{"state": {}, "param_groups": [{"lr": 1e-4}]}],
    }
    torch.save(checkpoint, tmp_path / "stage1.ckpt")
    with pytest.raises(pickle.UnpicklingError, match=r"Unsupported global"):
        torch.load(tmp_path / "stage1.ckpt", weights_only=True)  # as their real file does

    import_weights("hybrid-depth-authors-stage1", tmp_path / "stage1.ckpt", tmp_path / "coarse")

    from hybriddepth.config import load_config

    options = load_config("monodepth2_hybrid_authors").model.depth_args
    net = create_depth_net(
        "hybrid_rn50_vitb14", **{**options, "clip_weights": None, "dino_weights": None}
    )
    contents = load_stage1(net, tmp_path / "coarse")  # what model.init_from does
    assert contents["imported_from"] == "stage1.ckpt"
    torch.testing.assert_close(
        net.encoder.dino.model.blocks[3].attn.qkv.weight,
        state["model.dinov2.blocks.3.attn.qkv.weight"],
    )
    torch.testing.assert_close(
        net.prompts.text.text_projection, state["model.clip.text_projection"]
    )
    torch.testing.assert_close(
        net.encoder.clip_proj[2].weight, state["model.clip_align_conv.2.weight"]
    )


# --- the archive reader ------------------------------------------------------------------------


class _Trap:
    """Pickles as a call that would create a file if anything ran it."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return (pathlib.Path.touch, (self.path,))


def test_the_archive_reader_rebuilds_tensors_and_runs_nothing(tmp_path) -> None:
    base = torch.arange(12, dtype=torch.float32).reshape(3, 4)
    state = OrderedDict(
        weight=base,
        view=base[1:, ::2],  # a strided view sharing the storage
        count=torch.tensor(7, dtype=torch.int64),
        flags=torch.tensor([True, False]),
        half=torch.ones(2, 2, dtype=torch.float16),
        param=torch.nn.Parameter(torch.full((2,), 0.5)),
    )
    marker = tmp_path / "ran"
    torch.save(
        {"state_dict": state, "trap": _Trap(marker), "hyper_parameters": _Hyperparameters()},
        tmp_path / "x.ckpt",
    )
    found = archive_state_dict(tmp_path / "x.ckpt")
    assert not marker.exists()
    assert list(found) == list(state)
    for key, value in state.items():
        assert found[key].dtype == value.dtype and torch.equal(found[key], value.detach()), key


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"not a zip", r"cannot be read as a torch archive \(BadZipFile"),
        (None, r"no state_dict of tensors in the checkpoint"),
    ],
    ids=["not-an-archive", "no-state-dict"],
)
def test_the_archive_reader_refuses_what_is_not_a_checkpoint(tmp_path, content, message) -> None:
    path = tmp_path / "x.ckpt"
    if content is None:
        torch.save({"epoch": 1}, path)
    else:
        path.write_bytes(content)
    with pytest.raises(CheckpointError, match=message):
        archive_state_dict(path)


@pytest.mark.parametrize(
    ("size", "stride", "offset"),
    [((1 << 40,), (0,), 0), ((3,), (2,), 0), ((2,), (1,), 3), ((2,), (-1,), 1), ((2, 2), (2,), 0)],
    ids=["stride-0-blow-up", "past-the-end", "offset-past-the-end", "negative-stride", "rank"],
)
def test_a_tensor_outside_its_storage_is_refused(size, stride, offset) -> None:
    from hybriddepth.models.weights import _rebuild_tensor

    with pytest.raises(pickle.UnpicklingError, match="outside its storage"):
        _rebuild_tensor(torch.zeros(4), offset, size, stride)
    assert torch.equal(_rebuild_tensor(torch.arange(4.0), 1, (3,), (1,)), torch.tensor([1.0, 2, 3]))
