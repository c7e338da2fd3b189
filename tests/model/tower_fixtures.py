"""Tiny random-weight Hugging Face model folders for the pretrained towers (model/towers.py):
the real transformers classes saved with ``save_pretrained``, and a real tokenizer.json built
offline with the ``tokenizers`` library, so that a test reads them as it would a user's folder.

Each ``write_tiny_*(folder)`` writes into ``folder`` (created) and returns it. Hidden size 32,
2 layers, 2 heads, 32-pixel images in 8-pixel patches: a folder is written and loaded in well
under a second. Import it from another test folder with
``sys.path.insert(0, str(REPO / "tests" / "model"))`` (the tests are not a package).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

PROMPTS = (
    "grasp the red mug by its handle",
    "pick up the blue scissors",
    "hold the knife at its grip",
    "take the small green bottle",
    "grasp the spoon",
)
SMALL = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64)
IMAGE = dict(image_size=32, patch_size=8)
BERT_MAX_POSITIONS = 16
CLIP_MAX_POSITIONS = 77  # CLIP's own: its tokenizer and text model are built around 77
CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
CLIP_STD = [0.26862954, 0.26130258, 0.27577711]
BERT_SPECIALS = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"]
CLIP_SPECIALS = ["<|startoftext|>", "<|endoftext|>"]


def _save(cls, config, folder: Path) -> Path:
    import torch

    torch.manual_seed(0)  # the random weights are the same on every run
    model = cls(config)
    folder.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(folder))
    return folder


def _write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=1), encoding="utf-8")


def _preprocessor(folder: Path, mean, std) -> None:
    _write_json(folder / "preprocessor_config.json", {
        "image_mean": mean, "image_std": std, "size": {"shortest_edge": IMAGE["image_size"]},
        "crop_size": {"height": IMAGE["image_size"], "width": IMAGE["image_size"]},
    })


def _tokenizer_config(folder: Path, cls: str, max_length: int) -> None:
    """As the hub's folders have it: transformers' AutoTokenizer picks the class by it."""
    _write_json(folder / "tokenizer_config.json", {"tokenizer_class": cls, "model_max_length": max_length})


def bert_tokenizer():
    """WordPiece over the prompts' words, with BERT's normaliser, pre-tokeniser and
    post-processor ([CLS] ... [SEP]): the pipeline transformers' BertTokenizer rebuilds."""
    from tokenizers import Tokenizer, decoders, normalizers, pre_tokenizers, processors
    from tokenizers.models import WordPiece

    words = sorted({w for p in PROMPTS for w in p.split()})
    vocab = {t: i for i, t in enumerate(BERT_SPECIALS + words + ["##s", "##er"])}
    tok = Tokenizer(WordPiece(vocab, unk_token="[UNK]"))
    tok.normalizer = normalizers.BertNormalizer(lowercase=True)
    tok.pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    tok.post_processor = processors.BertProcessing(("[SEP]", vocab["[SEP]"]), ("[CLS]", vocab["[CLS]"]))
    tok.decoder = decoders.WordPiece()
    return tok


def _learn_bpe(words: list[str], merges: int) -> list[tuple[str, str]]:
    """BPE merges learnt from ``words``: the most frequent pair first, ties by the pair
    itself. (tokenizers' BpeTrainer breaks ties in hash order, so its ids differ from one
    process to the next; fixtures should not.)"""
    from collections import Counter

    counts = Counter(words)
    symbols = {w: [*w[:-1], w[-1] + "</w>"] for w in counts}  # CLIP marks a word's end
    learnt = []
    for _ in range(merges):
        pairs = Counter()
        for w, s in symbols.items():
            for pair in zip(s, s[1:]):
                pairs[pair] += counts[w]
        if not pairs:
            break
        best = min(pairs, key=lambda p: (-pairs[p], p))
        learnt.append(best)
        for w, s in symbols.items():
            out, i = [], 0
            while i < len(s):
                if tuple(s[i : i + 2]) == best:
                    out.append(s[i] + s[i + 1])
                    i += 2
                else:
                    out.append(s[i])
                    i += 1
            symbols[w] = out
    return learnt


def clip_tokenizer():
    """A byte-level BPE learnt in memory from the prompts, with CLIP's normaliser,
    pre-tokeniser, ``</w>`` word ends and post-processor (<|startoftext|> ... <|endoftext|>):
    the pipeline transformers' CLIPTokenizer rebuilds."""
    from tokenizers import Regex, Tokenizer, decoders, normalizers, pre_tokenizers, processors
    from tokenizers.models import BPE

    merges = _learn_bpe([w for p in PROMPTS for w in p.split()], merges=60)
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    tokens = CLIP_SPECIALS + alphabet + [a + "</w>" for a in alphabet] + [a + b for a, b in merges]
    vocab = {t: i for i, t in enumerate(dict.fromkeys(tokens))}
    tok = Tokenizer(BPE(vocab, merges, continuing_subword_prefix="", end_of_word_suffix="</w>",
                        unk_token="<|endoftext|>", fuse_unk=False))
    tok.normalizer = normalizers.Sequence(
        [normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "), normalizers.Lowercase()]
    )
    split = r"""<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"""
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(split), behavior="removed", invert=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False),
    ])
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens(CLIP_SPECIALS)
    bos, eos = (vocab[t] for t in CLIP_SPECIALS)
    tok.post_processor = processors.RobertaProcessing(
        ("<|endoftext|>", eos), ("<|startoftext|>", bos), trim_offsets=False, add_prefix_space=False
    )
    return tok


def write_tiny_bert(folder) -> Path:
    from transformers import BertConfig, BertModel

    folder = Path(folder)
    tok = bert_tokenizer()
    config = BertConfig(**SMALL, vocab_size=tok.get_vocab_size(), max_position_embeddings=BERT_MAX_POSITIONS,
                        pad_token_id=0)
    _save(BertModel, config, folder)
    tok.save(str(folder / "tokenizer.json"))
    _tokenizer_config(folder, "BertTokenizer", BERT_MAX_POSITIONS)
    return folder


def write_tiny_clip(folder, vocab_merges: bool = False) -> Path:
    """A whole CLIP model (both towers, as the hub's folders hold them). ``vocab_merges``
    writes the older tokenizer files, vocab.json and merges.txt, instead of tokenizer.json."""
    from transformers import CLIPConfig, CLIPModel

    folder = Path(folder)
    tok = clip_tokenizer()
    bos, eos = (tok.token_to_id(t) for t in CLIP_SPECIALS)
    text = dict(SMALL, vocab_size=tok.get_vocab_size(), max_position_embeddings=CLIP_MAX_POSITIONS,
                bos_token_id=bos, eos_token_id=eos, pad_token_id=eos)
    config = CLIPConfig(text_config=text, vision_config=dict(SMALL, **IMAGE), projection_dim=16)
    _save(CLIPModel, config, folder)
    if vocab_merges:
        tok.model.save(str(folder))  # vocab.json and merges.txt
    else:
        tok.save(str(folder / "tokenizer.json"))
    _tokenizer_config(folder, "CLIPTokenizer", CLIP_MAX_POSITIONS)
    _preprocessor(folder, CLIP_MEAN, CLIP_STD)
    return folder


def write_tiny_vit(folder, preprocessor: bool = True) -> Path:
    """A ViT; its preprocessor_config.json says mean and std 0.5, as google/vit-* do.
    Without ``preprocessor`` the tower falls back to ImageNet's values."""
    from transformers import ViTConfig, ViTModel

    folder = _save(ViTModel, ViTConfig(**SMALL, **IMAGE), Path(folder))
    if preprocessor:
        _preprocessor(folder, [0.5, 0.5, 0.5], [0.5, 0.5, 0.5])
    return folder


def write_tiny_dinov2(folder, registers: int = 4) -> Path:
    """A DINOv2, with ``registers`` register tokens (the dinov2_with_registers model type)
    or, with 0, the plain one."""
    from transformers import Dinov2Config, Dinov2Model, Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    folder = Path(folder)
    small = dict(SMALL)
    small.pop("intermediate_size")  # DINOv2 sizes its MLP by mlp_ratio
    if registers:
        config = Dinov2WithRegistersConfig(**small, **IMAGE, mlp_ratio=2, num_register_tokens=registers)
        _save(Dinov2WithRegistersModel, config, folder)
    else:
        _save(Dinov2Model, Dinov2Config(**small, **IMAGE, mlp_ratio=2), folder)
    _preprocessor(folder, [0.485, 0.456, 0.406], [0.229, 0.224, 0.225])
    return folder
