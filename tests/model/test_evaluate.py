"""model.evaluate end to end on a tiny (untrained) model and few samples: every row the
issue asks for is there, with the right counts, and the CLI writes the JSON."""

from __future__ import annotations

import json

import pytest
import torch

from core.schedule import NoiseSchedule
from model.config import TrainConfig
from model.evaluate import CONSISTENCY_STEPS, ODE_STEPS, main, swapped
from model.data.synthetic import SyntheticDataset
from model.networks import LLGD, ModelConfig
from model.train import save_weights

TINY = dict(input_size=64, width=8, dim=32, heads=2, fusion_layers=1, condition_dim=32, hidden=32, local_grid=3)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    torch.manual_seed(0)
    paths = {}
    for objective in ("consistency", "regression"):
        cfg = TrainConfig(objective=objective, model=ModelConfig(**TINY))
        model = LLGD(cfg.model, NoiseSchedule(), objective)
        paths[objective] = tmp / f"{objective}.pt"
        save_weights(paths[objective], model, cfg, {1: [1000.0], 3: [1000.0, 200.0, 20.0]}, {})
    return paths


def test_evaluation_json(weights, tmp_path):
    out = tmp_path / "eval.json"
    main(["--checkpoint", str(weights["consistency"]), "--regression", str(weights["regression"]),
          "--json", str(out), "--samples", "30", "--full"])
    result = json.loads(out.read_text())
    assert result["data"].startswith("synthetic")  # the checkpoint's own source
    rows = {(r["sampler"], r["steps"], r["split"]): r for r in result["rows"]}
    for split in ("test_seen", "test_unseen"):
        n_present = sum(s.present for s in SyntheticDataset(split, 30))
        for steps in CONSISTENCY_STEPS:
            assert rows[("consistency", steps, split)]["n"] == n_present
            assert rows[("consistency", steps, split)]["left_out"] == {"target absent": 30 - n_present}
        for steps in ODE_STEPS:
            assert 0 <= rows[("ode", steps, split)]["success"] <= 1
        assert rows[("regression", None, split)]["n"] == n_present
        swap = rows[("consistency-swapped", 3, split)]
        assert swap["n"] < n_present  # one-object scenes left out, and counted
        assert swap["n"] + swap["left_out"]["no other object in the image"] == n_present
        assert rows[("consistency-merged", 3, split)]["n"] == n_present
        assert rows[("consistency", 3, split)]["latency_ms"] > 0
    assert {r["split"] for r in result["presence"]} == {"test_seen", "test_unseen"}
    assert all(0 <= r["auroc"] <= 1 and r["n"] == 30 for r in result["presence"])
    assert {r["kind"] for r in result["by_kind"]} == {"combination", "template", "synonym"}
    assert "whole" in {r["part"] for r in result["by_part"]}
    assert {(r["sampler"], r["steps"]) for r in result["summary"]} >= {("consistency", 3), ("regression", None)}


def test_swapped_prompts_name_another_object():
    ds = SyntheticDataset("test_seen", 40)
    present = [s for s in ds if s.present]
    kept, prompts = swapped(ds, present)
    assert kept and len(kept) == len(prompts)
    assert all(len(s.meta["objects"]) > 1 for s in kept)
    assert sum(p != s.prompt for p, s in zip(prompts, kept)) > 0.8 * len(kept)


def test_merged_prediction_of_one_draw_is_that_draw(weights):
    from model.predict import Predictor
    from model.text import TextFeatures
    from model.train import load_weights

    model, time_points, _ = load_weights(weights["consistency"])
    predictor = Predictor(model, TextFeatures(), time_points)
    samples = [s for s in SyntheticDataset("test_seen", 12) if s.present]
    single = predictor.predict(samples, "consistency", 3, seed=5)
    merged = predictor.predict_merged(samples, 3, seed=5, hypotheses=1)
    for a, b in zip(single, merged):
        assert abs(a.x - b.x) < 1e-6 and abs(a.y - b.y) < 1e-6 and abs(a.angle - b.angle) < 1e-6
    assert len(predictor.predict_merged(samples, 3, seed=5, hypotheses=16)) == len(samples)


def test_paired_bootstrap_of_checkpoints():
    import numpy as np

    from model.compare import paired_bootstrap, seed_h

    rng = np.random.default_rng(0)
    a = {split: rng.random((2, 200)) < 0.5 for split in ("test_seen", "test_unseen")}
    better = {split: v | (rng.random(v.shape) < 0.3) for split, v in a.items()}  # a's successes and more
    assert np.all(paired_bootstrap(a, a, resamples=50) == 0.0)  # the same scenes for both: no difference at all
    diffs = paired_bootstrap(better, a, resamples=200)
    assert np.all(diffs > 0) and abs(diffs.mean() - (seed_h(better).mean() - seed_h(a).mean())) < 0.03
    seen, unseen = a["test_seen"][1].mean(), a["test_unseen"][1].mean()
    assert seed_h(a)[1] == pytest.approx(2 * seen * unseen / (seen + unseen))


def test_compare_cli(weights, capsys):
    from model.compare import main as compare

    compare([str(weights["consistency"]), str(weights["consistency"]), "--seeds", "2", "--samples", "12"])
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 and "H by seed" in lines[0] and "H +0.0000" in lines[2]
    with pytest.raises(ValueError, match="regression"):
        compare([str(weights["regression"]), "--seeds", "1", "--samples", "4"])


def test_swapped_within_a_dataset_takes_another_object_s_prompt_of_the_same_image():
    import numpy as np

    from model.data.sample import Sample
    from model.evaluate import swapped_within

    image = np.zeros((4, 4, 3), np.uint8)
    s = [Sample(image, p, [], meta={"image_id": i, "object_id": o})
         for p, i, o in [("mug", "a", 0), ("mug handle", "a", 0), ("spoon", "a", 1), ("ball", "b", 0)]]
    kept, prompts = swapped_within(s)
    assert [k.prompt for k in kept] == ["mug", "mug handle", "spoon"] and prompts == ["spoon", "spoon", "mug"]
