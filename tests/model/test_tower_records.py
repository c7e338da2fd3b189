"""A checkpoint records the weights of every frozen tower it reads, the text tower's too
(model.train.towers_of), and load_weights refuses one whose folder now holds other weights:
tiny BERT and CLIP folders in the real format (tests/model/tower_fixtures.py), a tiny model
saved with each as its text encoder, no training."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"  # before transformers is imported: it reads this once

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))  # the tests are not a package
from tower_fixtures import SMALL, write_tiny_bert, write_tiny_clip  # noqa: E402

from core.schedule import NoiseSchedule  # noqa: E402
from model.config import TrainConfig  # noqa: E402
from model.networks import LLGD, ModelConfig  # noqa: E402
from model.towers import TowerError  # noqa: E402
from model.train import load_weights, save_weights  # noqa: E402

TINY = dict(input_size=64, width=8, dim=32, heads=2, fusion_layers=1, condition_dim=32, hidden=32, local_grid=3)
POINTS = {1: [1000.0], 3: [1000.0, 300.0, 30.0]}


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("text-towers")
    return {"bert": write_tiny_bert(root / "bert"), "clip": write_tiny_clip(root / "clip")}


def saved_model(tmp_path: Path, spec: str) -> Path:
    """A tiny untrained model reading the text encoder ``spec``, saved as model.train does."""
    torch.manual_seed(0)
    text_dim = 0 if spec == "minilm" else SMALL["hidden_size"]
    cfg = TrainConfig(model=ModelConfig(**TINY, text_encoder=spec, text_dim=text_dim))
    path = tmp_path / "model.pt"
    save_weights(path, LLGD(cfg.model, NoiseSchedule()).eval(), cfg, POINTS, {"steps": 0, "train_minutes": 0.0, "hardware": "test"})
    return path


def other_weights(folder: Path, kind: str) -> None:
    """The folder's model trained on a little (one weight moved), saved over it in place: the
    folder name, config and tokenizer as they were, the weights not."""
    from transformers import BertModel, CLIPModel

    model = (CLIPModel if kind == "clip" else BertModel).from_pretrained(str(folder))
    with torch.no_grad():
        next(model.parameters()).view(-1)[0] += 0.5
    model.save_pretrained(str(folder))


@pytest.mark.parametrize("kind", ["bert", "clip"])
def test_a_text_tower_with_other_weights_is_refused_in_one_line_naming_the_folder(written, tmp_path, kind):
    folder = tmp_path / kind  # a copy: the weights are changed below
    shutil.copytree(written[kind], folder)
    weights = saved_model(tmp_path, f"{kind}:{folder}")
    model, _, record = load_weights(weights)  # the weights it was saved with: loads
    assert record["towers"]["text"].startswith(f"{kind}:{kind}@") and model.cfg.text_encoder == f"{kind}:{folder}"

    other_weights(folder, kind)
    with pytest.raises(TowerError, match="text tower") as refused:
        load_weights(weights)
    assert str(folder) in str(refused.value) and "\n" not in str(refused.value)


def test_a_record_from_before_the_text_entry_still_loads(written, tmp_path):
    """Checkpoints written before the text tower was recorded (the committed default model's
    among them) name no text tower: there is nothing to check, and they load as before."""
    folder = tmp_path / "bert"
    shutil.copytree(written["bert"], folder)
    weights = saved_model(tmp_path, f"bert:{folder}")
    record = torch.load(weights, map_location="cpu", weights_only=True)
    del record["towers"]["text"]
    torch.save(record, weights)
    assert load_weights(weights)[2]["towers"] == {}


def test_minilm_is_recorded_by_the_weights_of_its_package(tmp_path):
    from model.text import ENCODER_NAME, model_dir
    from model.towers import weights_digest

    _, _, record = load_weights(saved_model(tmp_path, "minilm"))
    assert record["towers"] == {"text": f"minilm:{ENCODER_NAME}@{weights_digest(model_dir())[:16]}"}
