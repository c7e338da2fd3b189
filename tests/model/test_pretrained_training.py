"""The paper's encoders in the model: tiny random-weight CLIP, ViT, DINOv2 and BERT folders
(tests/model/tower_fixtures.py) as ``model.encoder`` / ``model.text_encoder``, trained a
few steps through model.train on the synthetic source, and the default checkpoint unchanged."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))  # the tests are not a package
from tower_fixtures import IMAGE, write_tiny_bert, write_tiny_clip, write_tiny_dinov2, write_tiny_vit  # noqa: E402

from model.config import TrainConfig, apply_overrides  # noqa: E402
from model.losses import objective_losses  # noqa: E402
from model.predict import Predictor  # noqa: E402
from model.text import TextFeatures  # noqa: E402
from model.towers import TowerError  # noqa: E402
from model.stream import batch_of, to_batch  # noqa: E402
from model.train import WEIGHTS, head_options, load_weights, total_loss, train  # noqa: E402
from model.trainset import Shards  # noqa: E402

TINY = [
    f"model.input_size={IMAGE['image_size']}", "model.width=8", "model.dim=32", "model.heads=2", "model.fusion_layers=1",
    "model.condition_dim=32", "model.hidden=64", "model.local_grid=3", "model.local_spacing=4", "train_samples=160",
    "val_samples=16", "batch_size=16", "warmup_steps=2", "log_every=2", "data_workers=1", "tune_steps=1", "N=50",
    "lr=3e-3", "eval_every_minutes=1000", "bf16=false", "threads=1",
]


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("towers")
    return {"clip": write_tiny_clip(root / "clip"), "bert": write_tiny_bert(root / "bert"),
            "vit": write_tiny_vit(root / "vit"), "dinov2": write_tiny_dinov2(root / "dinov2")}


def _losses(run: Path) -> list[dict]:
    return [r for r in map(json.loads, (run / "log.jsonl").read_text().splitlines()) if r["kind"] == "train"]


def _fixed_batch_loss(weights: Path, cfg: TrainConfig) -> float:
    """L_total of ``weights`` on the pack's first 16 samples with fixed noise (seed 0): the
    same batch and draws for every model, so two models' numbers compare."""
    model, _, _ = load_weights(weights)
    pack = next(Path(cfg.cache_dir).glob("*-shards"))
    batch = to_batch(batch_of(Shards(pack).read(range(16))), torch.device("cpu"))
    boundaries = torch.tensor(model.schedule.boundaries(cfg.N), dtype=torch.float32)
    torch.manual_seed(0)
    with torch.no_grad():
        losses = objective_losses(model, model, batch, boundaries, cfg.grounding_sigma, **head_options(cfg, cfg.grasp_draw))
    return total_loss(losses, cfg).item()


@pytest.mark.parametrize("image, text", [("clip", "clip"), ("vit", "bert"), ("dinov2", "minilm"), ("cnn", "bert")])
def test_a_few_steps_with_each_encoder_kind_make_the_losses_fall(folders, tmp_path, image, text):
    image_spec = {"clip": f"clip:{folders['clip']}", "vit": f"hf:{folders['vit']}", "dinov2": f"hf:{folders['dinov2']}",
                  "cnn": "cnn"}[image]
    text_spec = {"clip": f"clip:{folders['clip']}", "bert": f"bert:{folders['bert']}", "minilm": "minilm"}[text]
    keys = TINY + [f"model.encoder={image_spec}", f"model.text_encoder={text_spec}", f"cache_dir={tmp_path / 'cache'}"]
    # one step (the start, nearly) and 30 from the same seed, scored on the same batch and noise
    runs = {steps: train(apply_overrides(TrainConfig(), keys + [f"max_steps={steps}", f"run_dir={tmp_path / str(steps)}"]))
            for steps in (1, 30)}
    cfg = apply_overrides(TrainConfig(), keys)
    before, after = (_fixed_batch_loss(runs[steps], cfg) for steps in (1, 30))
    assert after < 0.9 * before, (before, after)
    model, time_points, record = load_weights(runs[30])
    assert record["model_config"]["text_dim"] == (0 if text == "minilm" else TextFeatures.shared(text_spec).dim)
    if image != "cnn":  # the tower's frozen weights did not move; the projection into the fusion did
        tower = model.encoder.image.tower.model
        fresh = type(model.encoder.image.tower)(image_spec).model
        assert all(torch.equal(a, b) for a, b in zip(tower.state_dict().values(), fresh.state_dict().values()))
        assert not any(k.startswith("encoder.image.tower.") for k in record["state_dict"])  # the folder's, not the checkpoint's
        assert record["towers"]["image"].startswith(f"{image_spec.split(':')[0]}:{image}@")
    from model.data.synthetic import SyntheticDataset

    samples = [s for s in SyntheticDataset("test_seen", 4) if s.present]
    preds = Predictor(model, None, time_points).predict(samples, "consistency", 3, seed=0)
    assert len(preds) == len(samples)


def test_the_input_size_follows_the_tower_where_it_is_not_given(folders, tmp_path):
    """``model.encoder=clip:DIR`` alone trains: the input size is the tower's resolution,
    recorded as a number in the run's config, the pack's name and the weights; our CNN keeps 128."""
    keys = [k for k in TINY if not k.startswith("model.input_size=")]
    cfg = apply_overrides(TrainConfig(), keys + [f"model.encoder=clip:{folders['clip']}", "max_steps=2",
                                                 f"run_dir={tmp_path / 'run'}", f"cache_dir={tmp_path / 'cache'}"])
    assert cfg.model.input_size == 0  # not given
    weights = train(cfg)
    size = IMAGE["image_size"]
    assert load_weights(weights)[2]["model_config"]["input_size"] == size
    assert json.loads((tmp_path / "run" / "config.json").read_text())["model"]["input_size"] == size
    assert [p.name for p in (tmp_path / "cache").glob(f"*-{size}px-*")]
    from model.networks import ModelConfig

    # the built-ins keep 128, as the default model was trained (its recorded config: the same bundle)
    default = json.loads((Path(__file__).parents[2] / "models" / "default" / "config.json").read_text())["model"]
    assert ModelConfig().resolved().input_size == ModelConfig(encoder="vit").resolved().input_size == 128
    assert ModelConfig().resolved().to_dict() | default == ModelConfig().resolved().to_dict()
    assert ModelConfig(input_size=96).resolved().input_size == 96


def test_a_tower_refuses_another_input_size_and_needs_a_folder(folders, tmp_path):
    cfg = apply_overrides(TrainConfig(), TINY + ["model.input_size=64", f"model.encoder=clip:{folders['clip']}",
                                                 f"run_dir={tmp_path / 'run'}", f"cache_dir={tmp_path / 'cache'}"])
    with pytest.raises(ValueError, match=f"model.input_size=64 does not fit .*resolution is {IMAGE['image_size']}"):
        train(cfg)
    assert not (tmp_path / "cache").exists()  # refused before any packing
    missing = tmp_path / "no-such-clip"
    cfg = apply_overrides(TrainConfig(), TINY + [f"model.encoder=clip:{missing}", f"run_dir={tmp_path / 'run2'}", f"cache_dir={tmp_path / 'cache'}"])
    with pytest.raises(TowerError, match=f"{missing}: no such folder") as e:
        train(cfg)
    assert "\n" not in str(e.value)


def test_predictor_refuses_text_features_of_another_encoder(folders):
    cfg = apply_overrides(TrainConfig(), TINY + [f"model.text_encoder=bert:{folders['bert']}"])
    from model.networks import LLGD
    from model.train import schedule_of

    model = LLGD(apply_overrides(cfg, ["model.text_dim=32"]).model, schedule_of(cfg))
    with pytest.raises(ValueError, match="reads the text encoder"):
        Predictor(model, TextFeatures.shared("minilm"))


def test_the_committed_default_checkpoint_loads_as_before():
    model, time_points, record = load_weights(Path(__file__).parents[2] / "models" / "default" / WEIGHTS)
    assert model.cfg.text_encoder == "minilm" and model.cfg.text_dim == 0 and model.cfg.encoder == "cnn"
    assert model.encoder.text_proj[0].in_features == 384
    assert "text_encoder" not in record["model_config"]  # written before the key: its default is what it had


@pytest.mark.slow
def test_the_committed_default_checkpoint_evaluates_as_before():
    """Its 3-step success on both fixed test splits (seed 0), as model.evaluate scores it,
    against the models/default/evaluation.json written when it was trained, before the
    towers. On the AVX2 EPYC this reproduces exactly; the margin of 3 scenes lets another
    CPU's float kernels flip a borderline scene, where changes to the model's path move more
    (on test_seen: the third time point 900 -> 702, 9 scenes; the images shifted 2 px, 42)."""
    from model.evaluate import _successes, test_sets

    folder = Path(__file__).parents[2] / "models" / "default"
    recorded = {r["split"]: r for r in json.loads((folder / "evaluation.json").read_text())["rows"]
                if r["sampler"] == "consistency" and r["steps"] == 3}
    model, time_points, record = load_weights(folder / WEIGHTS)
    predictor = Predictor(model, None, time_points)
    data = TrainConfig.from_dict(record["train_config"]).data  # its own source, as model.evaluate reads it
    splits = test_sets(data, None, model.cfg.input_size, log=lambda *_: None)
    assert set(splits) == set(recorded) == {"test_seen", "test_unseen"}
    for split, (samples, _, _) in splits.items():
        present = [s for s in samples if s.present]
        flags = _successes(predictor, present, "consistency", 3, seed=0)
        assert len(flags) == recorded[split]["n"]
        assert abs(sum(flags) - recorded[split]["success"] * len(flags)) <= 3, (split, sum(flags) / len(flags))


def test_the_packed_image_tokens_give_the_loss_of_the_live_tower_on_float16_features(folders, tmp_path):
    """A frozen tower's patch tokens are packed once (image_tokens.npy) and the model reads
    them in place of the images: the same losses, with the same noise, as the tower run live
    on the images with its output rounded to float16 as the pack stores it."""
    from model.networks import LLGD
    from model.text import TextFeatures
    from model.train import schedule_of
    from model.trainset import TOKENS, pack

    keys = TINY + [f"model.encoder=clip:{folders['clip']}", f"cache_dir={tmp_path / 'cache'}"]
    cached, live = (apply_overrides(TrainConfig(), keys + [f"image_feature_cache={on}"]) for on in ("true", "false"))
    text = TextFeatures.shared("minilm")
    tokens_pack, images_pack = Shards(pack(cached, text)[0]), Shards(pack(live, text)[0])
    assert tokens_pack.folder != images_pack.folder and tokens_pack.identity["image_tower"].startswith("clip:clip@")
    assert (tokens_pack.folder / "shard-00000" / f"{TOKENS}.npy").exists()
    assert not (images_pack.folder / "shard-00000" / f"{TOKENS}.npy").exists()

    torch.manual_seed(0)
    model = LLGD(cached.model, schedule_of(cached)).eval()
    tower = model.encoder.image.tower
    rows = range(16)
    by_tokens, by_images = (to_batch(batch_of(p.read(rows)), torch.device("cpu")) for p in (tokens_pack, images_pack))
    assert by_tokens.image.shape == (16, tower.grid**2, tower.dim) and by_images.image.dim() == 4
    with torch.no_grad():  # the packed tokens are the tower's, rounded to float16
        live_tokens = model.encoder.image.patch_tokens(by_images.image)
    assert torch.allclose(by_tokens.image, live_tokens.half().float(), rtol=2e-3, atol=1e-4)
    boundaries = torch.tensor(model.schedule.boundaries(cached.N), dtype=torch.float32)

    def losses(batch):
        torch.manual_seed(0)
        with torch.no_grad():
            return objective_losses(model, model, batch, boundaries, cached.grounding_sigma,
                                    **head_options(cached, cached.grasp_draw))

    from_cache = losses(by_tokens)
    rounding = tower.register_forward_hook(lambda module, args, out: out.half().float())
    try:
        from_tower = losses(by_images)
    finally:
        rounding.remove()
    for k, v in from_cache.items():
        assert abs(v.item() - from_tower[k].item()) <= 1e-5 * abs(from_tower[k].item()) + 1e-9, (k, v, from_tower[k])
