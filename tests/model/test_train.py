"""The trainer on a tiny config: losses fall, checkpoints resume, weights round-trip, the
sampler is deterministic, and DDP runs with 2 CPU processes under torchrun."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from core.sampler import check_time_points
from core.schedule import NoiseSchedule
from model.config import TrainConfig, apply_overrides
from model import trainset
from model.data.sources import DataConfig
from model.data.synthetic import DATASET_VERSION, SyntheticDataset
from model.data.synthetic.copy import main as copy_main
from model.finetune import RECIPE, finetune, finetune_config
from model.refit import CONDITIONS, REPLAY_CONDITIONS
from model.predict import Predictor
from model.text import TextFeatures
from bench.common import cpu_flags
from model.networks import LLGD
from model.train import (WEIGHTS, Objective, autocast_dtype, cpu_has_native_bf16, ema_update, load_weights, schedule_of,
                         train, tune_time_points)

TINY = [
    "model.input_size=64", "model.width=8", "model.dim=32", "model.heads=2", "model.fusion_layers=1",
    "model.condition_dim=32", "model.hidden=64", "model.local_grid=3", "train_samples=240", "val_samples=24",
    "batch_size=16", "warmup_steps=5", "log_every=5", "data_workers=1", "tune_steps=2,3", "N=50", "lr=3e-3",
    "eval_every_minutes=1000", "bf16=false",
]


def tiny_config(tmp_path: Path, *extra: str) -> TrainConfig:
    return apply_overrides(TrainConfig(), TINY + [f"run_dir={tmp_path / 'run'}", f"cache_dir={tmp_path / 'cache'}", *extra])


def _log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("train")
    return train(tiny_config(tmp, "max_steps=60", "snapshot_minutes=0")).parent


def test_losses_fall(trained):
    rows = [r for r in _log(trained) if r["kind"] == "train"]
    assert len(rows) == 12
    for key in ("detection", "grounding", "score"):  # per-batch values are noisy: compare means
        first, last = (np.mean([r[key] for r in part]) for part in (rows[:4], rows[-4:]))
        assert last < first, (key, first, last)
    for name in ("config.json", "checkpoint.pt", WEIGHTS, "curves.png"):
        assert (trained / name).stat().st_size > 0


def test_weights_round_trip_and_deterministic_sampling(trained):
    model, time_points, record = load_weights(trained / WEIGHTS)
    assert record["steps"] == 60 and record["objective"] == "consistency"
    assert record["hardware"].endswith(", cpu, float32")  # TINY sets bf16=false
    for steps, points in time_points.items():
        assert len(points) == steps and check_time_points(points, model.schedule)
    samples = [s for s in SyntheticDataset("test_seen", 12) if s.present]
    predictor = Predictor(model, TextFeatures(), time_points)
    a = predictor.predict(samples, "consistency", 3, seed=5)
    b = predictor.predict(samples, "consistency", 3, seed=5)
    c = predictor.predict(samples, "consistency", 3, seed=6)
    assert a == b and a != c
    again, _, _ = load_weights(trained / WEIGHTS)
    assert Predictor(again, TextFeatures(), time_points).predict(samples, "consistency", 3, seed=5) == a


def test_resume_goes_on_from_the_checkpoint(trained, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes((trained / "checkpoint.pt").read_bytes())
    cfg = tiny_config(tmp_path, "max_steps=70")
    cfg.cache_dir = str(trained.parent / "cache")
    train(cfg, resume=True)
    rows = [r for r in _log(run) if r["kind"] == "train"]
    assert [r["step"] for r in rows] == [65, 70]  # 60 steps were already done


def test_snapshot_keeps_tuned_weights_of_that_moment(trained):
    early, points, record = load_weights(trained / "model-0min.pt")
    assert record["steps"] == 1 and sorted(points) == [1, 2, 3]
    final, _, _ = load_weights(trained / WEIGHTS)
    assert any(not torch.equal(a, b) for a, b in zip(early.state_dict().values(), final.state_dict().values()))


def test_bf16_autocast_only_where_the_cpu_computes_bfloat16_natively(tmp_path):
    # torch's own probe against the kernel's flags: emulated bfloat16 is ~9x slower than float32
    if not Path("/proc/cpuinfo").exists():
        pytest.skip("no /proc/cpuinfo (not Linux): no CPU flags to check torch's probe against")
    native = bool({"amx_bf16", "avx512_bf16"} & set(cpu_flags()))
    assert cpu_has_native_bf16() == native
    cfg = tiny_config(tmp_path, "bf16=true")
    assert Objective(LLGD(cfg.model, schedule_of(cfg)), cfg).autocast == (torch.bfloat16 if native else None)
    cfg = tiny_config(tmp_path, "bf16=false")
    assert Objective(LLGD(cfg.model, schedule_of(cfg)), cfg).autocast is None


def test_a_gpu_autocasts_as_gpu_precision_says_and_the_cpu_as_bf16_does(tmp_path):
    # the choice only: no GPU runs here (docs/model.md says what was run where)
    for precision, dtype in (("bf16", torch.bfloat16), ("fp16", torch.float16), ("float32", None)):
        cfg = tiny_config(tmp_path, f"gpu_precision={precision}", "bf16=false")
        assert autocast_dtype(cfg, "cuda") == dtype and autocast_dtype(cfg, "cpu") is None
    with pytest.raises(ValueError, match="gpu_precision must be one of bf16, fp16, float32"):
        tiny_config(tmp_path, "gpu_precision=fp8").checked()


def test_ema_update():
    model, ema = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    before = ema.weight.detach().clone()
    ema_update(ema, model, decay=0.9)
    assert torch.allclose(ema.weight, 0.9 * before + 0.1 * model.weight.detach())


def test_time_point_tuning_extends_schedules(trained):
    model, _, _ = load_weights(trained / WEIGHTS)
    samples = list(SyntheticDataset("train", 30, seed=11))
    chosen = tune_time_points(Predictor(model, TextFeatures()), samples, (4,), seeds=(0,), log=lambda m: None)
    assert sorted(chosen) == [1, 2, 3, 4]
    for steps in (2, 3, 4):
        assert chosen[steps][: steps - 1] == chosen[steps - 1]  # each extends the shorter one
        check_time_points(chosen[steps], model.schedule)


def test_time_point_tuning_that_prefers_eps_still_extends_every_schedule():
    """A validation score that rewards the last point nearest eps drives the tuner to the
    edge (1.01 for eps = 1, the grid's lowest), where no rounded candidate is left below:
    it must still find one (the midpoint) for every longer schedule."""
    from types import SimpleNamespace

    from core.grasp import Grasp
    from core.schedule import NoiseSchedule

    samples = [s for s in SyntheticDataset("train", 8, seed=11) if s.present]

    class NearEps:  # the model's stand-in: a right grasp when the schedule ends near eps
        model = SimpleNamespace(schedule=NoiseSchedule())
        time_points: dict = {}

        def condition(self, present):
            return None

        def predict(self, present, sampler, steps, seed, condition=None):
            near = self.time_points[steps][-1] < 1.05
            return [s.grasps[0] if near else Grasp(-500.0, -500.0, 1.0, 1.0, 0.0) for s in present]

    chosen = tune_time_points(NearEps(), samples, (6,), seeds=(0,), log=lambda m: None)
    assert sorted(chosen) == [1, 2, 3, 4, 5, 6]
    for steps in range(2, 7):
        check_time_points(chosen[steps], NoiseSchedule())
        assert chosen[steps][: steps - 1] == chosen[steps - 1]


def test_tune_rewrites_the_time_points_of_a_weights_file(trained, tmp_path):
    from model.tune import main as tune_main

    weights = tmp_path / "model.pt"
    weights.write_bytes((trained / WEIGHTS).read_bytes())
    tune_main(["--checkpoint", str(weights), "--steps", "4", "--val-samples", "20"])
    model, points, record = load_weights(weights)
    assert sorted(points) == [1, 2, 3, 4] and record["steps"] == 60
    for steps in (2, 3, 4):
        assert points[steps][: steps - 1] == points[steps - 1]
        check_time_points(points[steps], model.schedule)


def test_regression_baseline_trains(tmp_path):
    weights = train(tiny_config(tmp_path, "objective=regression", "max_steps=10"))
    model, time_points, _ = load_weights(weights)
    assert model.objective == "regression" and time_points == {1: [1000.0]}


def test_coupled_grasp_draw_trains(tmp_path):
    run = train(tiny_config(tmp_path, "grasp_draw=coupled", "draws_per_condition=3", "max_steps=10")).parent
    rows = [r for r in _log(run) if r["kind"] == "train"]
    assert len(rows) == 2 and all(np.isfinite(r["detection"]) and np.isfinite(r["consistency"]) for r in rows)
    config = json.loads((run / "config.json").read_text())
    assert (config["grasp_draw"], config["draws_per_condition"], config["model"]["film"]) == ("coupled", 3, True)
    assert load_weights(run / WEIGHTS)[0].cfg.film


def test_weights_from_before_film_load_without_it(tmp_path):
    weights = train(tiny_config(tmp_path, "model.film=false", "draws_per_condition=1", "max_steps=5"))
    record = torch.load(weights, weights_only=True)
    del record["model_config"]["film"]  # as written before the field existed
    torch.save(record, tmp_path / "old.pt")
    old, time_points, _ = load_weights(tmp_path / "old.pt")
    assert not old.cfg.film
    samples = [s for s in SyntheticDataset("test_seen", 6) if s.present]
    predict = lambda model: Predictor(model, TextFeatures(), time_points).predict(samples, "consistency", 3, seed=1)
    assert predict(old) == predict(load_weights(weights)[0])


def test_fine_tune_from_weights_switches_refine_on(trained, tmp_path):
    """``init_from``: a run starts from a model.pt, and a module switched on since
    (``refine``) starts at its own initialisation and trains; a weights file of another
    objective is refused."""
    start = trained / WEIGHTS
    run = train(tiny_config(tmp_path, f"init_from={start}", "model.refine=true", "model.refine_channels=4",
                            "max_steps=6", "log_every=1", "tune_steps=1")).parent
    fresh_run = train(tiny_config(tmp_path / "fresh", "model.refine=true", "model.refine_channels=4",
                                  "max_steps=6", "log_every=1", "tune_steps=1")).parent
    # started from trained weights, the first step's losses are those of a trained model
    first = lambda run: [r for r in _log(run) if r["kind"] == "train"][0]["detection"]
    assert first(run) < first(fresh_run), (first(run), first(fresh_run))
    assert json.loads((run / "config.json").read_text())["init_from"] == str(start)
    tuned = load_weights(run / WEIGHTS)[0]
    assert tuned.cfg.refine and tuned.consistency.refine_in.weight.abs().sum() > 0  # the branch trained
    with pytest.raises(ValueError, match="regression"):
        train(tiny_config(tmp_path / "wrong", f"init_from={start}", "objective=regression", "max_steps=1"))


def test_fine_tune_on_a_folder_of_a_new_kind_with_replay(trained, tmp_path):
    """"Teach it my objects": a few steps from a trained model.pt on a folder dataset of a
    kind the start never saw (scissors), 70 % of each batch replayed synthetic scenes."""
    photos = tmp_path / "scissors"
    copy_main(["--layout", "folder", "--out", str(photos), "--kinds", "scissors", "--train", "40", "--val", "8",
               "--test", "0", "--workers", "1"])
    start = trained / WEIGHTS
    folder = ["data.source=folder", f"data.root={photos}", f"data.splits_dir={photos / 'splits'}", "data.val_split=val"]
    # the start's own configuration (its cache_dir holds the 240 scenes it trained on), then RECIPE
    cfg = finetune_config(start, folder + [f"run_dir={tmp_path / 'run'}", "replay_samples=240", "max_steps=6",
                                           "log_every=1", "tune_steps=1", "warmup_steps=2"])
    assert cfg.model.to_dict() == load_weights(start)[2]["model_config"]  # the start's architecture
    # validation: the 8 scissors scenes and replayed synthetic ones in the replay's share
    # (replay r: 8 x r / (1 - r) of them)
    validation = [s.meta["dataset"] for s in trainset.training_source(cfg)[2]()]
    replayed = round(8 * RECIPE["replay"] / (1 - RECIPE["replay"]))
    assert validation == ["folder"] * 8 + [DATASET_VERSION] * replayed
    final = finetune(cfg, refit_steps=5)
    run, stage1 = final.parent, final.parent / "stage1"
    config = json.loads((stage1 / "config.json").read_text())
    assert config["init_from"] == str(start) and config["data"]["source"] == "folder"
    assert {k: config[k] for k in ("replay", "lr", "ema_decay")} == {k: RECIPE[k] for k in ("replay", "lr", "ema_decay")}
    rows = [r for r in _log(stage1) if r["kind"] == "train"]
    assert len(rows) == 6 and all(np.isfinite(r["loss"]) for r in rows)
    first, _, first_record = load_weights(stage1 / WEIGHTS)
    tuned, _, record = load_weights(final)
    assert first_record["steps"] == 6 and record["steps"] == 6 and record["refit"]["steps"] == 5
    before = load_weights(start)[0].state_dict()
    assert any(not torch.equal(v, before[k]) for k, v in first.state_dict().items())  # stage 1 trained
    # the refit's conditions: the scissors scenes' and the replayed scenes', its heads moved
    own, replayed = np.load(run / CONDITIONS), np.load(run / REPLAY_CONDITIONS)
    assert len(own["rows"]) > 0 and len(replayed["rows"]) > 0
    moved = [k for k, v in tuned.state_dict().items() if not torch.equal(v, first.state_dict()[k])]
    assert moved and all(k.startswith(("score.", "consistency.")) for k in moved)
    with pytest.raises(ValueError, match="give the data to fine-tune on"):
        finetune_config(start, [])
    with pytest.raises(ValueError, match="replay"):
        train(tiny_config(tmp_path / "synthetic", "replay=0.5", "max_steps=1"))


def test_a_finetune_takes_its_data_from_its_keys_not_from_the_start(tmp_path):
    """A start trained on Cornell with a prompt of its own (and annotations kept apart):
    fine-tuning it on a folder keeps none of those data keys (data.prompt would be refused
    for a folder, annotations_root would be read as the folder's)."""
    record = torch.load(Path(__file__).resolve().parents[2] / "models" / "default" / WEIGHTS, map_location="cpu", weights_only=True)
    record["train_config"] = record["train_config"] | {"data": {"source": "cornell", "root": "/data/cornell",
                                                                "annotations_root": "/data/elsewhere",
                                                                "prompt": "grasp the cup"}}
    start = tmp_path / "cornell-start.pt"
    torch.save(record, start)
    cfg = finetune_config(start, ["data.source=folder", f"data.root={tmp_path}"])
    assert cfg.data == DataConfig(source="folder", root=str(tmp_path))


def test_ddp_with_two_cpu_processes(tmp_path):
    """torchrun, 2 processes, gloo: both ranks take part and stop together."""
    overrides = TINY + [f"run_dir={tmp_path / 'run'}", f"cache_dir={tmp_path / 'cache'}", "max_steps=10", "threads=1"]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "model.train"]
    for item in overrides:
        cmd += ["--set", item]
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=Path(__file__).parents[2])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 process(es)" in proc.stderr
    rows = [r for r in _log(tmp_path / "run") if r["kind"] == "train"]
    assert rows[-1]["step"] == 10 and np.isfinite(rows[-1]["loss"])
    assert rows[-1]["samples_per_s"] > 0
    model, _, record = load_weights(tmp_path / "run" / WEIGHTS)
    assert "x 2 process(es)" in record["hardware"]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_ranks_other_than_0_never_open_the_dataset(tmp_path):
    """Only rank 0 opens the reader (its index and digest of every key) and packs; the others
    are handed the pack's folder and read only cache_dir. Two torchrun launches of one
    process each (two "nodes" on this machine, static rendezvous): rank 1's data.root names
    no folder, so it fails if it opens the source (as every rank did before), and it waits
    for rank 0's pack without a collective of torch's default timeout."""
    photos = tmp_path / "photos"
    copy_main(["--layout", "folder", "--out", str(photos), "--train", "40", "--val", "8", "--test", "0", "--workers", "1"])
    keys = TINY + [f"run_dir={tmp_path / 'run'}", f"cache_dir={tmp_path / 'cache'}", "max_steps=5", "threads=1",
                   "data.source=folder", f"data.splits_dir={photos / 'splits'}", "data.val_split=val"]
    port, env = _free_port(), os.environ | {"OMP_NUM_THREADS": "1"}
    nodes = []
    for node, root in ((0, photos), (1, tmp_path / "not-on-this-node")):
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--node_rank", str(node), "--nproc_per_node",
               "1", "--master_addr", "127.0.0.1", "--master_port", str(port), "-m", "model.train"]
        for item in keys + [f"data.root={root}"]:
            cmd += ["--set", item]
        nodes.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                      cwd=Path(__file__).parents[2]))
    try:
        outs = [p.communicate(timeout=600) for p in nodes]
    finally:
        for p in nodes:
            p.kill()
    for p, (_, err) in zip(nodes, outs):
        assert p.returncode == 0, err[-3000:]
    assert "rank 1: waiting for rank 0 to pack the training set" in outs[1][1]
    assert "2 process(es)" in outs[0][1] and "packed" in outs[0][1]
    rows = [r for r in _log(tmp_path / "run") if r["kind"] == "train"]
    assert rows[-1]["step"] == 5 and np.isfinite(rows[-1]["loss"])
    assert "x 2 process(es)" in load_weights(tmp_path / "run" / WEIGHTS)[2]["hardware"]


def test_detection_weight_is_karras_capped():
    from core.schedule import NoiseSchedule
    from model.losses import detection_weight

    schedule = NoiseSchedule()
    t = torch.tensor(schedule.boundaries(2000)[1:], dtype=torch.float32)  # every t_{i+1} training draws
    w = detection_weight(schedule, t, 4.0)
    assert torch.isfinite(w).all() and w.max() == 4.0 and (w >= 1.0 - 1e-6).all()
    big = t > 200
    assert torch.allclose(w[big], (schedule.sigma_data / schedule.c_out(t[big])) ** 2)  # uncapped where it is small
    assert abs(w[-1].item() - 1.0) < 1e-3  # at T, x_T is all noise: λ = 1, as without weighting



def test_coupled_grasp_gives_each_grasp_a_share_of_the_noise():
    from model.losses import coupled_grasp

    # two real grasps far apart along x (a bottle's cap and body, say) and one padding row
    grasps = torch.tensor([[[-0.5, 0.0], [0.5, 0.0], [0.0, 0.0]]]).repeat(4000, 1, 1)
    mask = torch.tensor([[True, True, False]]).repeat(4000, 1)
    z = torch.randn(4000, 2, generator=torch.Generator().manual_seed(0))
    chosen = coupled_grasp(z, grasps, mask)
    assert torch.equal(chosen, grasps[:, 0] * (z[:, :1] < 0) + grasps[:, 1] * (z[:, :1] >= 0))  # the sign of z's x picks
    assert 0.45 < (chosen[:, 0] > 0).float().mean() < 0.55  # never the padding row, each half of the noise
    one = coupled_grasp(z[:3], torch.tensor([[[0.2, 0.3], [0.0, 0.0], [0.0, 0.0]]]).repeat(3, 1, 1),
                        torch.tensor([[True, False, False]]).repeat(3, 1))
    assert torch.equal(one, torch.tensor([[0.2, 0.3]]).repeat(3, 1))  # a single grasp whatever the noise


def test_coupled_grasp_is_chosen_by_the_noise_of_the_centre_alone():
    from model.losses import coupled_grasp

    # four grasps along a pen's barrel (y = 0), differing also in angle and size
    grasps = torch.tensor([[[x, 0.0, x, -x, 1.0, x] for x in (-0.6, -0.2, 0.2, 0.6)]]).repeat(2000, 1, 1)
    mask = torch.ones(2000, 4, dtype=torch.bool)
    z = torch.randn(2000, 6, generator=torch.Generator().manual_seed(1))
    chosen = coupled_grasp(z, grasps, mask, 0.5)
    z_other = z.clone()
    z_other[:, 2:] = torch.randn(2000, 4, generator=torch.Generator().manual_seed(2))
    assert torch.equal(chosen, coupled_grasp(z_other, grasps, mask, 0.5))  # only z's first two count
    assert torch.equal(chosen[:, 0] > 0, z[:, 0] > 0)  # the centre's noise, projected on the barrel, picks
    assert set(chosen[:, 0].tolist()) == set(grasps[0, :, 0].tolist())  # each grasp gets some of the noise


def test_mean_is_grasp_tells_a_row_of_grasps_from_a_cluster():
    from core.grasp import Grasp
    from model.losses import mean_is_grasp
    from model.pipeline import ENCODING

    def target(*centres):  # grasps 12 px open, 4 px jaws, across a part lying along x
        return torch.from_numpy(ENCODING.encode([Grasp(x, 64.0, 12.0, 4.0, 90.0) for x in centres], (128, 128)))

    grasps = torch.zeros(3, 3, 6)
    mask = torch.zeros(3, 3, dtype=torch.bool)
    for row, centres in enumerate([(40.0, 60.0), (63.0, 65.0), (50.0,)]):
        grasps[row, : len(centres)] = target(*centres)
        mask[row, : len(centres)] = True
    # 20 px apart their mean overlaps neither; 2 px apart it overlaps both; one grasp is its own mean
    assert mean_is_grasp(grasps, mask, 128).tolist() == [False, True, True]


def test_selective_grasp_draw_trains(tmp_path):
    run = train(tiny_config(tmp_path, "grasp_draw=selective", "draws_per_condition=2", "max_steps=10")).parent
    rows = [r for r in _log(run) if r["kind"] == "train"]
    assert len(rows) == 2 and all(np.isfinite(r["detection"]) and np.isfinite(r["consistency"]) for r in rows)


def test_interval_draw_puts_its_share_below_small_max():
    from model.losses import interval_draw

    torch.manual_seed(0)
    boundaries = torch.tensor(NoiseSchedule().boundaries(2000), dtype=torch.float32)
    plain = boundaries[interval_draw(boundaries, 20_000) + 1]
    mixed = boundaries[interval_draw(boundaries, 20_000, 0.5, 50.0) + 1]
    assert abs((plain <= 50).float().mean().item() - 0.049) < 0.01  # uniform: 49 of 1000 units
    assert abs((mixed <= 50).float().mean().item() - (0.5 + 0.5 * 0.049)) < 0.015
    assert mixed.min() >= boundaries[1] and mixed.max() <= boundaries[-1]


def test_uniform_grasp_never_draws_padding():
    from model.losses import uniform_grasp

    grasps = torch.tensor([[[1.0], [2.0], [0.0]], [[5.0], [0.0], [0.0]]]).repeat(1000, 1, 1)
    mask = torch.tensor([[True, True, False], [True, False, False]]).repeat(1000, 1)
    drawn = uniform_grasp(grasps, mask)[:, 0]
    assert set(drawn[0::2].tolist()) == {1.0, 2.0} and set(drawn[1::2].tolist()) == {5.0}
    assert 0.45 < (drawn[0::2] == 1.0).float().mean() < 0.55


def test_grasp_draw_is_checked(tmp_path):
    with pytest.raises(ValueError, match="grasp_draw"):
        tiny_config(tmp_path, "grasp_draw=nearest").checked()
    assert tiny_config(tmp_path, "grasp_draw=coupled").checked().grasp_draw == "coupled"
    assert TrainConfig().grasp_draw == "uniform"  # the paper's draw is the default


def test_refit_trains_the_heads_on_frozen_conditions(trained, tmp_path):
    """Stage 2 (model.refit): the encoder stays as it was, the heads move and their losses
    fall, the conditions are computed once and reused on resume, and the weights load."""
    from model.config import RefitConfig
    from model.refit import refit

    def config(steps: int) -> RefitConfig:
        return apply_overrides(RefitConfig(), [f"checkpoint={trained / WEIGHTS}", f"run_dir={tmp_path / 'refit'}",
                                               f"max_steps={steps}", "batch_size=32", "warmup_steps=2", "log_every=5",
                                               "eval_every_steps=1000", "lr=3e-3"]).checked()

    refit(config(40))
    run = tmp_path / "refit"
    before, _, _ = load_weights(trained / WEIGHTS)
    after, time_points, record = load_weights(run / WEIGHTS)
    encoder = lambda m: m.encoder.state_dict()
    assert all(torch.equal(v, encoder(after)[k]) for k, v in encoder(before).items())
    assert not torch.equal(before.consistency.F.head[-1].weight, after.consistency.F.head[-1].weight)
    assert record["refit"]["steps"] == 40 and record["refit"]["grasp_draw"] == "selective"
    assert record["steps"] == 60 and set(time_points) == {1, 2, 3}
    rows = [r for r in _log(run) if r["kind"] == "train"]
    assert len(rows) == 8 and rows[-1]["detection"] < rows[0]["detection"]
    assert any(r["kind"] == "val" and r.get("tuned") for r in _log(run))

    made = (run / CONDITIONS).stat().st_mtime_ns
    refit(config(50), resume=True)
    assert (run / CONDITIONS).stat().st_mtime_ns == made
    assert [r["step"] for r in _log(run) if r["kind"] == "train"][-2:] == [45, 50]
    assert load_weights(run / WEIGHTS)[2]["refit"]["steps"] == 50


def test_refit_keys_take_max_steps_and_the_old_steps_and_name_the_valid_ones():
    from dataclasses import fields

    from model.config import RefitConfig

    assert apply_overrides(RefitConfig(), ["max_steps=7"]).max_steps == 7
    assert apply_overrides(RefitConfig(), ["steps=9"]).max_steps == 9  # the alias REFIT_ARGS once used
    with pytest.raises(ValueError, match="unknown config key 'max_step' of RefitConfig; the keys are: ") as raised:
        apply_overrides(RefitConfig(), ["max_step=7"])
    assert all(f.name in str(raised.value) for f in fields(RefitConfig))
    with pytest.raises(ValueError, match=r"'modle' is no section of TrainConfig \(its sections: model"):
        apply_overrides(TrainConfig(), ["modle.dim=8"])
    with pytest.raises(ValueError, match=r"the keys are: .*model\.dim"):
        apply_overrides(TrainConfig(), ["model.dimm=8"])
    # docs/model.md names every refit key
    doc = (Path(__file__).parents[2] / "docs" / "model.md").read_text()
    assert all(f"`{f.name}`" in doc for f in fields(RefitConfig)), [f.name for f in fields(RefitConfig) if f"`{f.name}`" not in doc]
