"""The pretrained towers (model/towers.py) on tiny random-weight folders of the real
transformers classes (tests/model/tower_fixtures.py): shapes, equality with the underlying
model, the tokenizers, one-line errors for bad folders, freezing, the manifest's description,
the letterboxed input, and the export to ONNX."""

from __future__ import annotations

import json
import os
import shutil
import socket
import sys
import tempfile
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"  # before transformers is imported: it reads this once

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))  # the tests are not a package
from tower_fixtures import IMAGE, PROMPTS, write_tiny_bert, write_tiny_clip, write_tiny_dinov2, write_tiny_vit  # noqa: E402

from model.towers import (  # noqa: E402
    IMAGE_KINDS, IMAGENET_MEAN, IMAGENET_STD, TEXT_KINDS, ImageTower, TextTower, TowerError, is_pretrained, parse_spec,
)

LONG = "grasp the red mug by its handle and then " * 12  # longer than every max_length


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("towers")
    return {
        "clip": write_tiny_clip(root / "clip"),
        "clip_old": write_tiny_clip(root / "clip_old", vocab_merges=True),
        "bert": write_tiny_bert(root / "bert"),
        "vit": write_tiny_vit(root / "vit"),
        "dinov2": write_tiny_dinov2(root / "dinov2", registers=0),
        "dinov2_reg": write_tiny_dinov2(root / "dinov2_reg", registers=4),
    }


@pytest.fixture(autouse=True)
def no_network(monkeypatch):
    """Any attempt to open a connection fails the test: nothing may reach a hub."""

    def refuse(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def copy_without(folders, name: str, tmp_path: Path, *files: str) -> Path:
    out = tmp_path / name
    shutil.copytree(folders[name], out)
    for f in files:
        (out / f).unlink()
    return out


def one_line_error(exc_info, *parts: str) -> str:
    msg = str(exc_info.value)
    assert "\n" not in msg
    for part in parts:
        assert part in msg, (part, msg)
    return msg


# --- specs -------------------------------------------------------------------------------


def test_parse_spec():
    assert parse_spec("cnn", IMAGE_KINDS) == ("cnn", None)
    assert parse_spec("clip:/m/clip-b16", IMAGE_KINDS) == ("clip", Path("/m/clip-b16"))
    assert parse_spec("hf:~/dino", IMAGE_KINDS) == ("hf", Path.home() / "dino")
    assert parse_spec("bert:/m/bert", TEXT_KINDS) == ("bert", Path("/m/bert"))
    assert parse_spec("minilm", TEXT_KINDS) == ("minilm", None)
    assert not is_pretrained("vit") and is_pretrained("clip:/m") and not is_pretrained("minilm", TEXT_KINDS)
    for spec, allowed in [("resnet", IMAGE_KINDS), ("bert:/m", IMAGE_KINDS), ("hf:/m", TEXT_KINDS)]:
        with pytest.raises(ValueError) as exc:
            parse_spec(spec, allowed)
        one_line_error(exc, repr(spec), "expected one of")
    with pytest.raises(TowerError) as exc:
        parse_spec("clip", IMAGE_KINDS)
    one_line_error(exc, "needs a folder", "clip:<dir>")
    with pytest.raises(TowerError) as exc:
        parse_spec("cnn:/m", IMAGE_KINDS)
    one_line_error(exc, "takes no folder")
    with pytest.raises(TowerError) as exc:
        ImageTower("vit")
    one_line_error(exc, "our own encoder")


# --- image towers ------------------------------------------------------------------------

IMAGE_CASES = [("clip", "clip", 1), ("vit", "hf", 1), ("dinov2", "hf", 1), ("dinov2_reg", "hf", 5)]


@pytest.mark.parametrize("name,kind,n_special", IMAGE_CASES)
def test_image_tower_gives_the_models_patch_tokens(folders, name, kind, n_special):
    from transformers import AutoModel, CLIPVisionModel

    tower = ImageTower(f"{kind}:{folders[name]}")
    assert (tower.dim, tower.resolution, tower.patch, tower.grid, tower.n_special) == (32, 32, 8, 4, n_special)
    images = torch.randn(2, 3, 32, 32)
    with torch.no_grad():
        tokens = tower(images)
    assert tokens.shape == (2, 16, 32)
    cls = CLIPVisionModel if kind == "clip" else AutoModel
    ref = cls.from_pretrained(str(folders[name]), local_files_only=True, attn_implementation="eager").eval()
    with torch.no_grad():
        hidden = ref(pixel_values=images).last_hidden_state
    assert hidden.shape[1] == n_special + 16
    assert torch.equal(tokens, hidden[:, n_special:])


def test_image_mean_std_from_the_folder_or_the_familys_defaults(folders, tmp_path):
    assert ImageTower(f"clip:{folders['clip']}").mean == pytest.approx((0.48145466, 0.4578275, 0.40821073))
    assert ImageTower(f"hf:{folders['vit']}").std == (0.5, 0.5, 0.5)  # its preprocessor_config.json
    bare = write_tiny_vit(tmp_path / "vit_bare", preprocessor=False)
    tower = ImageTower(f"hf:{bare}")
    assert (tower.mean, tower.std) == (IMAGENET_MEAN, IMAGENET_STD)


@pytest.mark.parametrize("name,kind,last,norm", [
    ("clip", "clip", "model.encoder.layers.1.", None),  # CLIP's post_layernorm is not on the patch tokens' path
    ("vit", "hf", "model.layers.1.", "model.layernorm."),
    ("dinov2_reg", "hf", "model.encoder.layer.1.", "model.layernorm."),
])
def test_image_tower_is_frozen_but_its_last_layers(folders, name, kind, last, norm):
    spec = f"{kind}:{folders[name]}"
    frozen = ImageTower(spec)
    assert not any(p.requires_grad for p in frozen.parameters())
    assert not frozen.train().training and not frozen.model.training
    tower = ImageTower(spec, train_layers=1)
    trained = {n for n, p in tower.named_parameters() if p.requires_grad}
    expected = {n for n, _ in tower.named_parameters() if n.startswith(last) or (norm and n.startswith(norm))}
    assert trained == expected and any(n.startswith(last) for n in trained)
    assert not tower.train().training  # still eval: no dropout, no drop-path
    tokens = tower(torch.randn(1, 3, 32, 32))
    tokens.sum().backward()
    assert all(p.grad is not None for n, p in tower.named_parameters() if n in trained)
    with pytest.raises(ValueError, match="train_layers must be in 0..2"):
        ImageTower(spec, train_layers=3)


def test_image_tower_facts_for_the_manifest(folders):
    """What export/bundle.py's ``image_encoder`` records of a tower."""
    tower = ImageTower(f"hf:{folders['dinov2_reg']}")
    assert (tower.kind, tower.model_type, tower.dim, tower.resolution, tower.patch, tower.grid, tower.train_layers) == (
        "hf", "dinov2_with_registers", 32, 32, 8, 4, 0)
    assert (list(tower.mean), list(tower.std)) == (list(IMAGENET_MEAN), list(IMAGENET_STD))
    assert tower.identity.startswith("hf:dinov2_reg@")  # the folder's name, not its path
    assert str(folders["dinov2_reg"].parent) not in tower.identity


def test_a_tower_reads_the_pipeline_letterbox_in_its_own_normalisation(folders):
    """What the model feeds a tower: the pipeline's letterboxed, normalised image (never
    centre-cropped: a crop would cut off grasps near the borders), taken to the tower's own
    mean and std by TowerEncoder's per-channel affine map."""
    import torch

    from model.networks import ModelConfig, TowerEncoder
    from model.pipeline import model_image, normalise

    enc = TowerEncoder(ModelConfig(input_size=IMAGE["image_size"], encoder=f"clip:{folders['clip']}", dim=32))
    tower = enc.tower
    image = np.zeros((32, 64, 3), np.uint8)  # 64 wide, 32 high
    image[:] = (0, 255, 0)
    image[:, :8] = (255, 0, 0)  # the left and right borders: a crop would cut them off
    image[:, -8:] = (0, 0, 255)
    x = (torch.from_numpy(normalise(model_image(image, tower.resolution)[None])) * enc.scale + enc.shift).numpy()
    assert x.shape == (1, 3, 32, 32) and x.dtype == np.float32
    mean, std = np.array(tower.mean, np.float32), np.array(tower.std, np.float32)

    def norm(rgb):
        return ((np.array(rgb, np.float32) / 255 - mean) / std)[:, None]

    # resized to 32 x 16, pasted 8 rows down: 8 rows of grey above and below
    for rows in (slice(0, 8), slice(24, 32)):
        grey = np.broadcast_to(norm((128, 128, 128)), (3, 8 * 32))
        np.testing.assert_allclose(x[0, :, rows].reshape(3, -1), grey, atol=1e-5)
    np.testing.assert_allclose(x[0, :, 8:24, 0], np.broadcast_to(norm((255, 0, 0)), (3, 16)), atol=1e-5)
    np.testing.assert_allclose(x[0, :, 8:24, 31], np.broadcast_to(norm((0, 0, 255)), (3, 16)), atol=1e-5)
    np.testing.assert_allclose(x[0, :, 8:24, 16], np.broadcast_to(norm((0, 255, 0)), (3, 16)), atol=1e-5)


# --- text towers -------------------------------------------------------------------------


@pytest.mark.parametrize("name,kind,max_length", [("clip", "clip", 77), ("bert", "bert", 16)])
def test_text_tower_tokens_and_features_match_transformers(folders, name, kind, max_length):
    from transformers import AutoModel, AutoTokenizer, BertTokenizer, CLIPTextModel, CLIPTokenizer

    tower = TextTower(f"{kind}:{folders[name]}")
    assert (tower.dim, tower.max_length) == (32, max_length)
    assert tower.tokenizer_path == folders[name] / "tokenizer.json"
    hf_tok = AutoTokenizer.from_pretrained(str(folders[name]), local_files_only=True)
    assert isinstance(hf_tok, CLIPTokenizer if kind == "clip" else BertTokenizer)  # rebuilds the pipeline itself
    prompts = [*PROMPTS, "Grasp the RED mugs, please!", LONG]
    encs = tower.tokenizer.encode_batch(prompts)
    ref = hf_tok(prompts, truncation=True, max_length=max_length, padding=True)
    assert [e.ids for e in encs] == ref["input_ids"]
    assert [e.attention_mask for e in encs] == ref["attention_mask"]
    assert len(encs[-1].ids) == max_length and sum(encs[-1].attention_mask) == max_length  # truncated

    ids = torch.tensor([e.ids for e in encs])
    mask = torch.tensor([e.attention_mask for e in encs])
    with torch.no_grad():
        feats = tower(ids, mask)
    assert feats.shape == (len(prompts), max_length, 32)
    cls = CLIPTextModel if kind == "clip" else AutoModel
    model = cls.from_pretrained(str(folders[name]), local_files_only=True, attn_implementation="eager").eval()
    with torch.no_grad():
        assert torch.equal(feats, model(input_ids=ids, attention_mask=mask).last_hidden_state)
    assert not any(p.requires_grad for p in tower.parameters()) and not tower.train().training


def test_text_tower_facts_name_the_special_tokens(folders):
    """What export/bundle.py's manifest records of a text tower."""
    clip = TextTower(f"clip:{folders['clip']}")
    eos = {"token": "<|endoftext|>", "id": 1}
    assert (clip.kind, clip.name, clip.model_type, clip.dim, clip.max_length) == ("clip", "clip", "clip_text_model", 32, 77)
    assert json.loads(json.dumps(clip.special_tokens())) == {
        "pad": eos, "start": {"token": "<|startoftext|>", "id": 0}, "end": eos}
    assert TextTower(f"bert:{folders['bert']}").special_tokens() == {
        "pad": {"token": "[PAD]", "id": 0}, "start": {"token": "[CLS]", "id": 2}, "end": {"token": "[SEP]", "id": 3}}


def test_old_clip_folder_gets_a_tokenizer_json_built(folders, tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where the built tokenizer.json goes
    old = TextTower(f"clip:{folders['clip_old']}")
    assert not (folders["clip_old"] / "tokenizer.json").exists()  # the user's folder is left as it was
    assert old.tokenizer_path.is_file() and old.tokenizer_path.is_relative_to(tmp_path)
    new = TextTower(f"clip:{folders['clip']}")
    prompts = [*PROMPTS, LONG]
    assert [e.ids for e in old.tokenizer.encode_batch(prompts)] == [e.ids for e in new.tokenizer.encode_batch(prompts)]
    assert TextTower(f"clip:{folders['clip_old']}").tokenizer_path == old.tokenizer_path  # built once


def test_minilm_is_model_text_encoder():
    from model.text import MAX_TOKENS, TextEncoder, load_tokenizer, tokenize

    tower = TextTower("minilm")
    assert (tower.dim, tower.max_length, tower.tokenizer_path.name) == (384, MAX_TOKENS, "tokenizer.json")
    ids, mask = tokenize(load_tokenizer(), [PROMPTS[0], LONG])
    assert torch.equal(ids, tokenize(tower.tokenizer, [PROMPTS[0], LONG])[0])
    with torch.no_grad():
        assert torch.equal(tower(ids, mask), TextEncoder()(ids, mask))
    assert tower.name == tower.identity == "sentence-transformers/all-MiniLM-L6-v2"
    assert tower.special_tokens()["start"] == {"token": "[CLS]", "id": 101}
    assert not any(p.requires_grad for p in tower.parameters())


# --- bad folders: one line, naming the path and what is wrong ------------------------------


def test_missing_folder(tmp_path):
    gone = tmp_path / "nowhere"
    with pytest.raises(TowerError) as exc:
        ImageTower(f"clip:{gone}")
    one_line_error(exc, str(gone), "no such folder")
    with pytest.raises(TowerError) as exc:
        TextTower(f"bert:{gone}")
    one_line_error(exc, str(gone), "no such folder")


@pytest.mark.parametrize("name,files,what", [
    ("vit", ["config.json"], "missing config.json"),
    ("vit", ["model.safetensors"], "missing a weights file (model.safetensors or pytorch_model.bin)"),
    ("bert", ["tokenizer.json"], "missing tokenizer.json"),
    ("clip", ["tokenizer.json"], "missing tokenizer.json (or vocab.json and merges.txt)"),
    ("bert", ["config.json", "tokenizer.json"], "missing config.json, tokenizer.json"),
])
def test_missing_files(folders, tmp_path, name, files, what):
    folder = copy_without(folders, name, tmp_path, *files)
    kind = {"vit": "hf", "bert": "bert", "clip": "clip"}[name]
    tower = ImageTower if name == "vit" else TextTower
    with pytest.raises(TowerError) as exc:
        tower(f"{kind}:{folder}")
    one_line_error(exc, str(folder), what)


def test_sharded_weights_need_every_shard(folders, tmp_path):
    folder = copy_without(folders, "vit", tmp_path)
    (folder / "model.safetensors").rename(folder / "model-00001-of-00002.safetensors")
    shards = {"a": "model-00001-of-00002.safetensors", "b": "model-00002-of-00002.safetensors"}
    index = {"metadata": {}, "weight_map": shards}
    (folder / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(TowerError) as exc:
        ImageTower(f"hf:{folder}")
    one_line_error(exc, str(folder), "missing model-00002-of-00002.safetensors (named by model.safetensors.index.json)")


@pytest.mark.parametrize("spec,tower,what", [
    ("clip:{bert}", ImageTower, "model_type is 'bert', not a CLIP model"),
    ("clip:{vit}", TextTower, "model_type is 'vit', not a CLIP model"),
    ("hf:{bert}", ImageTower, "'bert' is not a ViT-like vision model"),
    ("hf:{clip}", ImageTower, "model_type is 'clip': use clip:"),
    ("bert:{clip}", TextTower, "model_type is 'clip': use clip:"),
])
def test_wrong_model_type(folders, spec, tower, what):
    spec = spec.format(**folders)
    with pytest.raises(TowerError) as exc:
        tower(spec)
    one_line_error(exc, spec.partition(":")[2], what)


def test_damaged_weights(folders, tmp_path):
    folder = copy_without(folders, "vit", tmp_path)
    (folder / "model.safetensors").write_bytes((folders["vit"] / "model.safetensors").read_bytes()[:300])
    with pytest.raises(TowerError) as exc:
        ImageTower(f"hf:{folder}")
    one_line_error(exc, str(folder), "could not load it")


def test_weights_of_another_model(folders, tmp_path):
    """A config that fits and weights that do not: the tower's tensors are missing from them."""
    folder = copy_without(folders, "dinov2", tmp_path, "model.safetensors")
    shutil.copy(folders["vit"] / "model.safetensors", folder / "model.safetensors")
    with pytest.raises(TowerError) as exc:
        ImageTower(f"hf:{folder}")
    one_line_error(exc, str(folder), "the weights lack")


# --- export --------------------------------------------------------------------------------


def test_towers_export_to_onnx(folders, tmp_path):
    """Eager attention traces to plain ops with the project's exporter settings
    (export/bundle.py: TorchScript, dynamo=False), and ONNX Runtime gives the same tokens
    at other batch sizes and prompt lengths than the traced ones."""
    import copy

    import onnxruntime as ort

    from export.bundle import OPSET

    def text_inputs(tower, prompts):
        encs = tower.tokenizer.encode_batch(prompts)
        return torch.tensor([e.ids for e in encs]), torch.tensor([e.attention_mask for e in encs])

    dino = copy.deepcopy(ImageTower(f"hf:{folders['dinov2_reg']}"))  # the EMA's copy exports too
    assert dino.model.embeddings.interpolate_pos_encoding.__self__ is dino.model.embeddings
    cases = [(ImageTower(f"clip:{folders['clip']}"), ["images"]), (dino, ["images"])]
    cases += [(TextTower(f"{k}:{folders[k]}"), ["input_ids", "attention_mask"]) for k in ("clip", "bert")]
    for i, (tower, names) in enumerate(cases):
        if names == ["images"]:
            traced, other = (torch.randn(2, 3, 32, 32),), (torch.randn(3, 3, 32, 32),)
            dynamic = {"images": {0: "b"}}
        else:
            traced, other = text_inputs(tower, list(PROMPTS[:2])), text_inputs(tower, [PROMPTS[4], LONG, PROMPTS[0]])
            dynamic = {n: {0: "b", 1: "l"} for n in names}
        path = tmp_path / f"tower{i}.onnx"
        torch.onnx.export(tower, traced, str(path), input_names=names, output_names=["tokens"], dynamic_axes=dynamic,
                          opset_version=OPSET, dynamo=False)
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        for args in (traced, other):
            (got,) = session.run(None, {n: a.numpy() for n, a in zip(names, args)})
            with torch.no_grad():
                np.testing.assert_allclose(got, tower(*args).numpy(), atol=1e-5)
