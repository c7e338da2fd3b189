"""Pretrained encoders ("towers") from a user's local Hugging Face model folders.

A spec names a tower: ``kind`` or ``kind:<folder>``.

- image: ``cnn`` and ``vit`` are our own encoders, trained from scratch (model/networks.py);
  ``clip:<dir>`` is the vision tower of a CLIP model, ``hf:<dir>`` any ViT-like vision
  transformer (ViT, DINOv2, DINOv2 with registers) through ``AutoModel``. Their image tokens
  are the patch tokens of ``last_hidden_state``: the CLS token and any register tokens dropped.
- text: ``minilm`` is today's frozen MiniLM (model/text.py), ``clip:<dir>`` the text tower of
  a CLIP model, ``bert:<dir>`` any BERT-like encoder through ``AutoModel``; their token
  features are ``last_hidden_state``.

Nothing is ever downloaded: folders are checked on disk first (a missing file is one line
of ``TowerError``, before transformers is asked, so there is no hub lookup and no long
traceback) and then loaded with ``local_files_only=True``. Attention is "eager", so that the
graphs export to ONNX as plain ops. A manifest records a tower by its attributes
(export/bundle.py): ``identity``, ``dim``, ``resolution``, ``patch``, ``mean``/``std``, and a
text tower's ``max_length`` and ``special_tokens()``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import types
from pathlib import Path

import torch
from torch import nn

IMAGE_KINDS = ("cnn", "vit", "clip", "hf")
TEXT_KINDS = ("minilm", "clip", "bert")
OWN_KINDS = ("cnn", "vit", "minilm")  # built into the project: they take no folder

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

WEIGHTS = ("model.safetensors", "pytorch_model.bin")
CLIP_TYPES = {"image": ("clip", "clip_vision_model"), "text": ("clip", "clip_text_model")}


class TowerError(ValueError):
    """A tower that cannot be used as asked; its message is one line that names the folder."""


def parse_spec(spec: str, allowed: tuple[str, ...]) -> tuple[str, Path | None]:
    """``"clip:/models/clip-b16"`` -> ``("clip", Path("/models/clip-b16"))``; ``"cnn"`` ->
    ``("cnn", None)``. ``allowed`` is IMAGE_KINDS or TEXT_KINDS."""
    kind, sep, rest = spec.partition(":")
    names = ", ".join(k if k in OWN_KINDS else f"{k}:<dir>" for k in allowed)
    if kind not in allowed:
        raise TowerError(f"unknown tower {spec!r}: expected one of {names}")
    if kind in OWN_KINDS:
        if sep:
            raise TowerError(f"tower {kind!r} is built in and takes no folder, got {spec!r}")
        return kind, None
    if not rest:
        raise TowerError(f"tower {kind!r} needs a folder: {kind}:<dir>, got {spec!r}")
    return kind, Path(rest).expanduser()


def is_pretrained(spec: str, allowed: tuple[str, ...] = IMAGE_KINDS) -> bool:
    """Whether the spec names a folder's pretrained tower (and not one of our own encoders)."""
    return parse_spec(spec, allowed)[1] is not None


# --- the folder, checked before transformers sees it -------------------------------------


def weights_digest(folder: Path) -> str:
    """sha256 over a folder's weight files (a sharded checkpoint's shards in name order):
    what names a tower's features in a pack's identity, so that other weights under the
    same folder name are never mistaken for these."""
    h = hashlib.sha256()
    for name in WEIGHTS:
        index = folder / f"{name}.index.json"
        files = sorted(set(_read_json(index)["weight_map"].values())) if index.is_file() else [name]
        if all((folder / f).is_file() for f in files):
            for f in files:
                with open(folder / f, "rb") as fh:
                    while chunk := fh.read(1 << 24):
                        h.update(chunk)
            return h.hexdigest()
    raise TowerError(f"{folder}: missing {_missing_weights(folder)}")


def folder_identity(spec: str) -> str:
    """A pretrained tower's kind, folder name and the first 16 hex digits of its weights'
    sha256: what a checkpoint and a pack record of it (the folder's path may differ between
    machines, its weights may not). Read from the files alone: nothing is loaded."""
    kind, folder = parse_spec(spec, IMAGE_KINDS + TEXT_KINDS)
    if folder is None:
        raise TowerError(f"{spec!r} is built in: it has no folder to name")
    if not folder.is_dir():
        raise TowerError(f"{folder}: no such folder")
    return f"{kind}:{folder.resolve().name}@{weights_digest(folder)[:16]}"


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise TowerError(f"{path}: not readable as JSON ({exc})") from None


def _missing_weights(folder: Path) -> str | None:
    """What is missing of the weights, or None when they are all there."""
    for name in WEIGHTS:
        if (folder / name).is_file():
            return None
        index = folder / f"{name}.index.json"
        if index.is_file():  # sharded: every shard the index names must be there
            shards = sorted(set(_read_json(index).get("weight_map", {}).values()))
            lost = [s for s in shards if not (folder / s).is_file()]
            return f"{lost[0]} (named by {index.name})" if lost else None
    return "a weights file (model.safetensors or pytorch_model.bin)"


def _check_folder(kind: str, folder: Path, role: str) -> None:
    """That config.json's model_type fits the kind (first: a folder of the wrong model is
    the news, not what else it lacks) and that every file the tower needs is there; ``role``
    is "image" or "text". (The loaded model's config, with its class defaults, is the one
    read afterwards.)"""
    where = f"{kind} {role} tower {folder}"
    if not folder.is_dir():
        raise TowerError(f"{where}: no such folder")
    if (folder / "config.json").is_file():
        _check_model_type(kind, role, _read_json(folder / "config.json"), where, folder)
    missing = [] if (folder / "config.json").is_file() else ["config.json"]
    if weights := _missing_weights(folder):
        missing.append(weights)
    if role == "text" and not (folder / "tokenizer.json").is_file():
        old_clip = kind == "clip" and (folder / "vocab.json").is_file() and (folder / "merges.txt").is_file()
        if not old_clip:
            missing.append("tokenizer.json" + (" (or vocab.json and merges.txt)" if kind == "clip" else ""))
    if missing:
        raise TowerError(f"{where}: missing {', '.join(missing)}")


def _check_model_type(kind: str, role: str, config: dict, where: str, folder: Path) -> None:
    mtype = config.get("model_type")
    if kind == "clip" and mtype not in CLIP_TYPES[role]:
        wanted = " or ".join(CLIP_TYPES[role])
        raise TowerError(f"{where}: config.json's model_type is {mtype!r}, not a CLIP model ({wanted})")
    if kind != "clip" and str(mtype).startswith("clip"):
        raise TowerError(f"{where}: config.json's model_type is {mtype!r}: use clip:{folder}")
    if kind == "hf" and not ("image_size" in config and "patch_size" in config):
        raise TowerError(
            f"{where}: config.json's model_type {mtype!r} is not a ViT-like vision model (no image_size and patch_size)"
        )
    if kind == "bert" and ("image_size" in config or "vision_config" in config or config.get("is_encoder_decoder")
                           or "max_position_embeddings" not in config):
        raise TowerError(f"{where}: config.json's model_type {mtype!r} is not a BERT-like text encoder")


class _NoLoadReport(logging.Filter):
    """transformers logs a long load report of the checkpoint's unused tensors (for a CLIP
    folder: all of the other tower's); what matters, missing ones, we check ourselves. A
    filter, not a higher level on the logger: transformers 5 runs (and logs) its
    tensor-parallel plan check whenever that logger's level is WARNING or above."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "LOAD REPORT" not in record.getMessage()


def _from_pretrained(cls, folder: Path, where: str) -> nn.Module:
    # as model/text.py does; huggingface_hub reads it when first imported, local_files_only is the guard
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    logger, quiet = logging.getLogger("transformers.modeling_utils"), _NoLoadReport()
    logger.addFilter(quiet)
    try:
        model, info = cls.from_pretrained(
            str(folder), local_files_only=True, attn_implementation="eager", output_loading_info=True
        )
    except Exception as exc:  # a damaged file raises anything: SafetensorError is no OSError
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise TowerError(f"{where}: transformers could not load it: {first}") from exc
    finally:
        logger.removeFilter(quiet)
    # a pooler is not on the tokens' path (and some checkpoints leave it out)
    missing = sorted(k for k in info["missing_keys"] if not k.startswith("pooler."))
    if missing:
        raise TowerError(f"{where}: the weights lack {len(missing)} of the model's tensors, e.g. {missing[0]}")
    return model.eval().requires_grad_(False)


def image_resolution(spec: str) -> int:
    """A pretrained image tower's resolution, from its folder's config alone (the weights are
    not read): what ``model.input_size`` follows where it is not given, known when a run
    starts, so that a wrong folder or size is refused before any packing. The config is
    the class's that ImageTower loads (transformers' defaults filled in), so the two agree."""
    kind, folder = parse_spec(spec, IMAGE_KINDS)
    if folder is None:
        raise TowerError(f"image tower {kind!r} is our own encoder (model/networks.py), not a pretrained one")
    where = f"{kind} image tower {folder}"
    _check_folder(kind, folder, "image")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # as _from_pretrained: nothing is looked up
    from transformers import AutoConfig, CLIPVisionConfig

    try:  # CLIPVisionConfig reads a whole CLIP folder's vision_config
        config = (CLIPVisionConfig if kind == "clip" else AutoConfig).from_pretrained(str(folder), local_files_only=True)
    except Exception as exc:  # as in _from_pretrained: whatever transformers raises, one line
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise TowerError(f"{where}: transformers could not read its config.json: {first}") from exc
    if not hasattr(config, "image_size") or not hasattr(config, "patch_size"):
        raise TowerError(f"{where}: config.json's model_type {config.model_type!r} has no image_size and patch_size")
    return _geometry(config, where)[0]


def _geometry(config, where: str) -> tuple[int, int]:
    """(resolution, patch) of a vision config: square, the resolution a multiple of the patch."""
    resolution = _square(config.image_size, "image_size", where)
    patch = _square(config.patch_size, "patch_size", where)
    if resolution % patch:
        raise TowerError(f"{where}: image_size {resolution} is not a multiple of patch_size {patch}")
    return resolution, patch


def _square(value, what: str, where: str) -> int:
    if isinstance(value, (list, tuple)):
        if len(set(value)) != 1:
            raise TowerError(f"{where}: {what} {list(value)} is not square")
        value = value[0]
    return int(value)


# --- the towers -------------------------------------------------------------------------


class ImageTower(nn.Module):
    """A pretrained vision transformer: (B, 3, R, R) float32, normalised with ``mean`` and
    ``std`` -> patch tokens (B, grid², dim), row by row. Frozen, except the last
    ``train_layers`` transformer layers (and the final layer norm, where it is on the
    tokens' path); always in eval mode, so dropout and drop-path stay off."""

    def __init__(self, spec: str, train_layers: int = 0) -> None:
        super().__init__()
        kind, folder = parse_spec(spec, IMAGE_KINDS)
        if folder is None:
            raise TowerError(f"image tower {kind!r} is our own encoder (model/networks.py), not a pretrained one")
        where = f"{kind} image tower {folder}"
        _check_folder(kind, folder, "image")
        from transformers import AutoModel, CLIPVisionModel

        self.kind, self.folder = kind, folder
        self.model = _from_pretrained(CLIPVisionModel if kind == "clip" else AutoModel, folder, where)
        cfg = self.model.config
        self.model_type = cfg.model_type
        self.dim = cfg.hidden_size
        self.resolution, self.patch = _geometry(cfg, where)
        self.grid = self.resolution // self.patch
        # tokens before the patches: the CLS token, then DINOv2's registers where it has them
        self.n_special = 1 + getattr(cfg, "num_register_tokens", 0)
        pre = folder / "preprocessor_config.json"
        pre = _read_json(pre) if pre.is_file() else {}
        mean, std = (CLIP_MEAN, CLIP_STD) if kind == "clip" else (IMAGENET_MEAN, IMAGENET_STD)
        self.mean = _triple(pre.get("image_mean", mean))
        self.std = _triple(pre.get("image_std", std))
        self.train_layers = train_layers
        self._unfreeze(train_layers, where)
        emb = getattr(self.model, "embeddings", None)
        positions = getattr(emb, "position_embeddings", None)
        if kind == "hf" and isinstance(positions, nn.Parameter) and positions.shape[1] == 1 + self.grid**2:
            # DINOv2 interpolates its position embeddings whenever it is traced, even at its
            # own size, with antialiased bicubic, which ONNX has no op for; at the tower's
            # fixed resolution they are used as they are (the same numbers). A bound method,
            # so that a deepcopy (the trainer's EMA) reads its own copy's embeddings.
            emb.interpolate_pos_encoding = types.MethodType(_own_positions, emb)

    def _unfreeze(self, k: int, where: str) -> None:
        if k == 0:
            return
        # where the families keep their blocks in transformers 5: ViT "layers", DINOv2
        # "encoder.layer", CLIP "encoder.layers"
        names = ("layers", "encoder.layer", "encoder.layers")
        layers = next((m for n in names if isinstance(m := _submodule(self.model, n), nn.ModuleList)), None)
        if layers is None:
            raise TowerError(f"{where}: cannot find the transformer layers of model_type {self.model_type!r} to train")
        if not 0 < k <= len(layers):
            raise ValueError(f"train_layers must be in 0..{len(layers)} for {where}, got {k}")
        for layer in layers[len(layers) - k :]:
            layer.requires_grad_(True)
        # CLIP's post_layernorm is not on last_hidden_state's path (only on the pooled
        # CLS): ViT's and DINOv2's ``layernorm`` is
        norm = getattr(self.model, "layernorm", None)
        if norm is not None:
            norm.requires_grad_(True)

    def train(self, mode: bool = True) -> "ImageTower":
        return super().train(False)  # eval always: the pretrained statistics and no dropout

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        hidden = self.model(pixel_values=images).last_hidden_state
        # a family whose extra tokens we do not know (checked eagerly: a trace sees the same shapes)
        if not torch.jit.is_tracing() and hidden.shape[1] != self.n_special + self.grid**2:
            raise TowerError(
                f"{self.kind} image tower {self.folder}: {hidden.shape[1]} tokens, expected "
                f"{self.n_special} + {self.grid}² patches"
            )
        return hidden[:, self.n_special :]

    @property
    def identity(self) -> str:
        """Kind, folder name and the weights' sha256: what a checkpoint records of the tower."""
        if not hasattr(self, "_identity"):
            self._identity = folder_identity(f"{self.kind}:{self.folder}")
        return self._identity


class TextTower(nn.Module):
    """A frozen text encoder: (input_ids, attention_mask), both (B, L) int64 -> token features
    (B, L, dim). ``tokenizer`` (a ``tokenizers.Tokenizer``, the library the service uses)
    adds the model's special tokens, truncates to ``max_length`` and pads to the longest in a
    batch with the model's pad token; ``tokenizer_path`` is the tokenizer.json it was read from."""

    def __init__(self, spec: str = "minilm") -> None:
        super().__init__()
        kind, folder = parse_spec(spec, TEXT_KINDS)
        self.spec, self.kind, self.folder = spec, kind, folder
        if folder is None:
            self._init_minilm()
            return
        where = f"{kind} text tower {folder}"
        _check_folder(kind, folder, "text")
        from tokenizers import Tokenizer
        from transformers import AutoModel, CLIPTextModel

        # CLIP's pooled (EOS) output is not used: the fusion reads every token's features
        self.model = _from_pretrained(CLIPTextModel if kind == "clip" else AutoModel, folder, where)
        cfg = self.model.config
        self.model_type = cfg.model_type
        self.name = folder.resolve().name
        self.dim = cfg.hidden_size
        self.max_length = cfg.max_position_embeddings
        tok_config = folder / "tokenizer_config.json"
        if tok_config.is_file():  # a tokenizer may be cut shorter than the positions (RoBERTa: 512 of 514)
            length = _read_json(tok_config).get("model_max_length")  # about 1e30 where it sets none
            if isinstance(length, int) and length < self.max_length:
                self.max_length = length
        self.tokenizer_path = folder / "tokenizer.json"
        if not self.tokenizer_path.is_file():
            self.tokenizer_path = _clip_tokenizer_json(folder)
        tok = Tokenizer.from_file(str(self.tokenizer_path))
        if kind == "clip":
            # CLIP pads with <|endoftext|>, as transformers' CLIPTokenizer does (openai's
            # config.json says pad_token_id 1, which is the token '"')
            pad_id, what = tok.token_to_id("<|endoftext|>"), "<|endoftext|>"
        else:
            pad_id, what = cfg.pad_token_id, f"config.json's pad_token_id {cfg.pad_token_id!r}"
        if pad_id is None or tok.id_to_token(pad_id) is None:
            raise TowerError(f"{where}: the pad token ({what}) is not in {self.tokenizer_path.name}")
        tok.enable_truncation(self.max_length)
        tok.enable_padding(pad_id=pad_id, pad_token=tok.id_to_token(pad_id))
        self.tokenizer = tok

    def _init_minilm(self) -> None:
        from model.text import ENCODER_NAME, MAX_TOKENS, TextEncoder, load_tokenizer, model_dir

        self.model = TextEncoder()
        self.model_type = self.model.bert.config.model_type
        self.name = ENCODER_NAME
        self.dim = self.model.bert.config.hidden_size
        self.max_length = MAX_TOKENS
        self.tokenizer = load_tokenizer(MAX_TOKENS)
        self.tokenizer_path = model_dir() / "tokenizer.json"

    def train(self, mode: bool = True) -> "TextTower":
        return super().train(False)  # frozen: dropout stays off

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        out = self.model(input_ids=input_ids, attention_mask=attention_mask)
        return out if self.kind == "minilm" else out.last_hidden_state  # TextEncoder gives the tensor

    @property
    def identity(self) -> str:
        """What names this tower's features (a pack's, a checkpoint's): MiniLM's model name,
        else kind, folder name and the weights' sha256."""
        if self.kind == "minilm":
            return self.name
        if not hasattr(self, "_identity"):
            self._identity = folder_identity(f"{self.kind}:{self.folder}")
        return self._identity

    def special_tokens(self) -> dict:
        """pad, start (BERT's CLS, CLIP's BOS) and end (SEP, EOS), each {"token", "id"}; the
        start and end are what the tokenizer's post-processor adds (None where it adds none)."""
        pad = self.tokenizer.padding
        added = self.tokenizer.encode("")  # nothing but the post-processor's tokens

        def token(i: int) -> dict | None:
            return {"token": added.tokens[i], "id": added.ids[i]} if added.ids else None

        return {"pad": {"token": pad["pad_token"], "id": pad["pad_id"]}, "start": token(0), "end": token(-1)}


def _own_positions(self, embeddings: torch.Tensor, height: int, width: int) -> torch.Tensor:
    return self.position_embeddings


def _submodule(module: nn.Module, name: str) -> nn.Module | None:
    try:
        return module.get_submodule(name)
    except AttributeError:
        return None


def _triple(value) -> tuple[float, float, float]:
    values = [float(value)] * 3 if isinstance(value, (int, float)) else [float(v) for v in value]
    if len(values) != 3:
        raise TowerError(f"image mean/std must have 3 channels, got {value!r}")
    return tuple(values)


def _clip_tokenizer_json(folder: Path) -> Path:
    """A tokenizer.json for an older CLIP folder that has only vocab.json and merges.txt,
    built by transformers' CLIPTokenizer (the one that reads those files). It is written
    under the temporary directory, named by the two files' hash, not into the user's folder
    (which may be read-only); the same files give the same path in every process."""
    from transformers import CLIPTokenizer

    digest = hashlib.sha256((folder / "vocab.json").read_bytes() + (folder / "merges.txt").read_bytes()).hexdigest()
    path = Path(tempfile.gettempdir()) / "llgd-tokenizers" / digest[:16] / "tokenizer.json"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        tok = CLIPTokenizer.from_pretrained(str(folder), local_files_only=True)
        part = path.with_suffix(f".{os.getpid()}.part")
        tok.backend_tokenizer.save(str(part))
        os.replace(part, path)  # atomic: a process beside this one reads a whole file or none
    return path
