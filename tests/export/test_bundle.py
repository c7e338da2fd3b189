"""Export of a tiny model: the bundle round-trips, verifies itself, refuses altered files and
newer formats, takes dynamic batch sizes, runs where torch cannot be imported, and is the
same bytes from two exports; its int8 graphs, their report and the service's choice of
precision on every branch of the rule."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from core.manifest import FORMAT_VERSION, BundleError, load_manifest, sha256_of, write_manifest
from core.schedule import NoiseSchedule
from export.__main__ import main as export_main
from model.config import TrainConfig
from model.networks import LLGD, ModelConfig
from model.train import save_weights
from service.runtime import Bundle, DeviceError, open_served, providers

ROOT = Path(__file__).parents[2]
TINY = dict(input_size=64, width=8, dim=32, heads=2, fusion_layers=1, condition_dim=32, hidden=32, local_grid=3)


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("export")
    torch.manual_seed(0)
    cfg = TrainConfig(model=ModelConfig(**TINY, film=False))  # the layout without FiLM; with it, below
    model = LLGD(cfg.model, NoiseSchedule()).eval()
    points = {1: [1000.0], 2: [1000.0, 100.0], 3: [1000.0, 300.0, 30.0]}
    save_weights(tmp / "model.pt", model, cfg, points, {"steps": 0, "train_minutes": 0.0, "hardware": "test"})
    out = tmp / "bundle"
    assert export_main(["--checkpoint", str(tmp / "model.pt"), "--out", str(out), "--parity-samples", "12"]) == 0
    return out


def report_of(bundle: Path) -> dict:
    """The export's measurements, beside the bundle (``<out>.report.json``)."""
    return json.loads(bundle.with_name(bundle.name + ".report.json").read_text())


INT8_ARGS = ["--quantize", "int8", "--parity-samples", "6", "--int8-samples", "8"]


@pytest.fixture(scope="module")
def int8_dir(bundle_dir) -> Path:
    """The same checkpoint exported as `make bundle` does: both precisions in one folder."""
    out = bundle_dir.with_name("both")
    assert export_main(["--checkpoint", str(bundle_dir.parent / "model.pt"), "--out", str(out), *INT8_ARGS]) == 0
    return out


def test_a_film_model_exports_and_passes_parity(tmp_path):
    """With FiLM, what the networks read of the condition is wider (γ(y) too); the bundle
    carries it through encoder.onnx to the step graphs."""
    torch.manual_seed(0)
    cfg = TrainConfig(model=ModelConfig(**TINY, film=True))
    model = LLGD(cfg.model, NoiseSchedule()).eval()
    for net in (model.consistency.F, model.score.net):  # away from the zero initialisation
        torch.nn.init.normal_(net.film.weight, std=0.3)
    save_weights(tmp_path / "model.pt", model, cfg, {1: [1000.0], 2: [1000.0, 100.0], 3: [1000.0, 300.0, 30.0]}, {"steps": 0, "train_minutes": 0.0, "hardware": "test"})
    out = tmp_path / "bundle"
    assert export_main(["--checkpoint", str(tmp_path / "model.pt"), "--out", str(out), "--parity-samples", "6"]) == 0
    assert report_of(out)["parity"]["passed"]
    enc = Bundle(out).encode([np.zeros((64, 64, 3), np.uint8)], ["pick up the ball"])
    hidden = TINY["hidden"]
    assert enc.consistency.shape == (1, hidden + hidden // 2 + 2) and enc.score.shape == (1, hidden + hidden // 2)


def test_a_refine_model_exports_and_passes_parity(tmp_path):
    """With ``refine``, the consistency network's condition carries the refine map, and its
    graph samples the map at each x_t (ONNX GridSample): parity at R = 1 and R = B."""
    torch.manual_seed(0)
    cfg = TrainConfig(model=ModelConfig(**TINY, refine=True, refine_channels=4))
    model = LLGD(cfg.model, NoiseSchedule()).eval()
    torch.nn.init.normal_(model.consistency.refine_in.weight, std=0.3)  # away from the zero initialisation
    save_weights(tmp_path / "model.pt", model, cfg, {1: [1000.0], 2: [1000.0, 20.0], 3: [1000.0, 300.0, 20.0]}, {"steps": 0, "train_minutes": 0.0, "hardware": "test"})
    out = tmp_path / "bundle"
    assert export_main(["--checkpoint", str(tmp_path / "model.pt"), "--out", str(out), "--parity-samples", "6"]) == 0
    assert report_of(out)["parity"]["passed"]
    enc = Bundle(out).encode([np.zeros((64, 64, 3), np.uint8)], ["pick up the ball"])
    hidden, side = TINY["hidden"], 64 // 4
    assert enc.consistency.shape == (1, hidden + hidden // 2 + 2 + 4 * side * side)


def test_bundle_holds_the_contract(bundle_dir):
    names = {p.name for p in bundle_dir.iterdir()}
    assert names == {"text.onnx", "encoder.onnx", "consistency.onnx", "score.onnx", "tokenizer.json", "manifest.json"}
    m = load_manifest(bundle_dir)
    assert m.format_version == FORMAT_VERSION and set(m.files) == names - {"manifest.json"}
    assert m.parity == {} and m.int8 is None and m.version == "0.3.0"  # no measurement, no precision suffix
    parity = report_of(bundle_dir)["parity"]
    assert parity["passed"] and parity["random"]["condition"] <= 1e-4 and parity["random"]["text_features"] <= 1e-4
    assert m.graphs["text"].outputs == ["text_features"] and "text_features" in m.graphs["encoder"].inputs
    assert m.time_points[3] == [1000.0, 300.0, 30.0] and m.preprocess.input_size == 64
    tok = json.loads((bundle_dir / "tokenizer.json").read_text())
    assert tok["truncation"]["max_length"] == m.text.max_tokens and tok["padding"] is None


@pytest.mark.parametrize("batch", [1, 3, 64])
def test_dynamic_batch_sizes(bundle_dir, batch):
    b = Bundle(bundle_dir)
    rng = np.random.default_rng(batch)
    images = [rng.integers(0, 255, (48 + i, 80, 3), dtype=np.uint8) for i in range(batch)]
    prompts = ["grasp the red mug by its handle", "pick up the ball"] * batch
    enc = b.encode(images, prompts[:batch])
    assert enc.condition.shape == (batch, b.manifest.condition_size) and enc.presence.shape == (batch,)
    assert np.all((enc.presence >= 0) & (enc.presence <= 1))
    assert enc.consistency.shape[0] == batch and enc.score.shape[0] == batch
    x0 = b.sample(enc.for_sampler("consistency"), "consistency", 3, rng)
    assert x0.shape == (batch, 6) and np.isfinite(x0).all()
    assert b.sample(enc.for_sampler("ode"), "ode", 4, rng).shape == (batch, 6)


@pytest.mark.parametrize("batch", [1, 5, 64])
def test_one_condition_row_is_broadcast_over_the_batch(bundle_dir, batch):
    """Format 3: consistency.onnx and score.onnx take one (t, condition) row for all rows of
    x_t, with the answer of that row repeated; the parity report checked it against torch."""
    b = Bundle(bundle_dir)
    rng = np.random.default_rng(batch)
    enc = b.encode([rng.integers(0, 255, (50, 70, 3), dtype=np.uint8)], ["grasp the red mug by its handle"])
    x = rng.standard_normal((batch, 6)).astype(np.float32)
    t = np.array([640.0], np.float32)
    for net, features in ((b.f, enc.consistency), (b.s, enc.score)):
        assert features.shape[0] == 1
        np.testing.assert_allclose(net(x, t, features), net(x, np.repeat(t, batch), np.repeat(features, batch, 0)), atol=1e-5)
    shared = b.sample(enc.consistency, "consistency", 3, np.random.default_rng(0), batch)
    repeated = b.sample(np.repeat(enc.consistency, batch, 0), "consistency", 3, np.random.default_rng(0))
    np.testing.assert_allclose(shared, repeated, atol=1e-5)
    random = report_of(bundle_dir)["parity"]["random"]
    assert max(random["x0_shared"], random["score_shared_relative"], random["condition_features_relative"]) <= 1e-4


@pytest.mark.parametrize("name", ["text.onnx", "encoder.onnx", "consistency.onnx", "score.onnx", "tokenizer.json"])
def test_a_flipped_byte_is_refused_naming_the_file(bundle_dir, tmp_path, name):
    copy = tmp_path / "bundle"
    copy.mkdir()
    for p in bundle_dir.iterdir():
        (copy / p.name).write_bytes(p.read_bytes())
    data = bytearray((copy / name).read_bytes())
    data[len(data) // 2] ^= 0x01
    (copy / name).write_bytes(bytes(data))
    with pytest.raises(BundleError, match=name.replace(".", r"\.")):
        Bundle(copy)


def test_a_newer_format_is_refused(bundle_dir, tmp_path):
    copy = tmp_path / "bundle"
    copy.mkdir()
    for p in bundle_dir.iterdir():
        (copy / p.name).write_bytes(p.read_bytes())
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["format_version"] = FORMAT_VERSION + 1
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="newer"):
        load_manifest(copy)


def test_an_older_format_is_refused_with_the_rebuild_command(bundle_dir, tmp_path):
    copy = tmp_path / "bundle"
    copy.mkdir()
    for p in bundle_dir.iterdir():
        (copy / p.name).write_bytes(p.read_bytes())
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["format_version"] = 2  # graphs that need the condition repeated for each row
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="older.*make bundle"):
        load_manifest(copy)


def test_missing_file_and_missing_manifest(bundle_dir, tmp_path):
    with pytest.raises(BundleError, match="no manifest.json"):
        load_manifest(tmp_path)
    copy = tmp_path / "bundle"
    copy.mkdir()
    for p in bundle_dir.iterdir():
        if p.name != "score.onnx":
            (copy / p.name).write_bytes(p.read_bytes())
    with pytest.raises(BundleError, match="score.onnx is missing"):
        load_manifest(copy)


def test_the_bundle_runs_without_torch(bundle_dir):
    """A fresh process where torch, transformers and sentence-transformers cannot be
    imported loads the bundle through service/ and samples grasps."""
    script = textwrap.dedent(f"""
        import sys, importlib.abc
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("torch", "transformers", "sentence_transformers", "model", "export"):
                    raise ImportError("blocked: " + name)
        sys.meta_path.insert(0, Block())
        import numpy as np
        from service.runtime import Bundle, DeviceError, open_served, providers
        b = Bundle({str(bundle_dir)!r})
        enc = b.encode([np.full((60, 90, 3), 120, np.uint8)], ["grasp the mug"])
        x0 = b.sample(enc.consistency, "consistency", 3, np.random.default_rng(0))
        g = b.to_image(x0, (90, 60))[0]
        assert not any(m.split(".")[0] in ("torch", "transformers", "sentence_transformers") for m in sys.modules)
        print("ok", g.width > 0)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "ok True"


def test_two_exports_of_one_checkpoint_are_the_same_bytes(int8_dir, tmp_path):
    """`make bundle` twice gives the same files: a second export of the checkpoint, in a
    process of its own (another hash seed, fresh ONNX exporter state), int8 graphs,
    calibration and start-up check included; only the report beside it may differ."""
    out = tmp_path / "again"
    proc = subprocess.run([sys.executable, "-m", "export", "--checkpoint", str(int8_dir.parent / "model.pt"), "--out", str(out),
                           *INT8_ARGS], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    first = {p.name: sha256_of(p) for p in sorted(int8_dir.iterdir())}
    second = {p.name: sha256_of(p) for p in sorted(out.iterdir())}
    assert first == second
    assert {"text.int8.onnx", "encoder.int8.onnx", "int8_check.npz", "manifest.json"} <= set(first)
    assert report_of(out)["parity"]["passed"] and not (out / "again.report.json").exists()  # beside, not inside


def test_int8_graphs_are_quantized_beside_the_float32_ones(int8_dir, bundle_dir):
    """One folder, both precisions: the int8 text and encoder graphs (MiniLM's MatMuls
    dynamically, the image encoder's convolutions statically), hashed in the manifest with
    the check file; the float32 files are those of a float32-only export; one version."""
    import onnx

    m = load_manifest(int8_dir)
    assert m.int8 is not None and m.int8.graphs == {"text": "text.int8.onnx", "encoder": "encoder.int8.onnx"}
    assert set(m.files) == {p.name for p in int8_dir.iterdir()} - {"manifest.json"}
    assert m.version == load_manifest(bundle_dir).version == "0.3.0"
    float32 = load_manifest(bundle_dir).files
    assert {k: v for k, v in m.files.items() if k in float32} == float32
    ops = {name: {n.op_type for n in onnx.load(str(int8_dir / name)).graph.node} for name in m.int8.graphs.values()}
    assert "MatMulInteger" in ops["text.int8.onnx"] or "DynamicQuantizeMatMul" in ops["text.int8.onnx"]
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops["encoder.int8.onnx"]
    from core.precision import INT8_CHECK_TOLERANCE

    assert m.int8.check.tolerance == INT8_CHECK_TOLERANCE and m.int8.check.file == "int8_check.npz"
    with np.load(int8_dir / m.int8.check.file) as data:
        assert {"image", "input_ids", "attention_mask", *m.int8.check.outputs} == set(data.files)


def test_int8_stays_close_and_its_report_names_the_cpu(int8_dir):
    from model.data.synthetic import SyntheticDataset

    s = SyntheticDataset("test_seen", 1)[0]
    f32 = Bundle(int8_dir).encode([s.image], [s.prompt])
    i8 = Bundle(int8_dir, precision="int8").encode([s.image], [s.prompt])
    a, b = f32.condition.ravel(), i8.condition.ravel()
    cosine = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    assert not np.array_equal(a, b) and cosine > 0.95, cosine  # changed by rounding, not broken
    report = report_of(int8_dir)["int8"]
    assert set(report["int8"]) == {"encoder_ms_batch1", "success_1", "success_3", "success_10"} and report["samples"] == 8
    assert set(report["cpu"]) == {"instruction_set", "arch", "int8_kernels"} and isinstance(report["fatal"], bool)
    assert max(report["startup_check_deviation"].values()) <= load_manifest(int8_dir).int8.check.tolerance


@pytest.mark.parametrize("kernels,drop,fatal", [(True, 0.02, True), (True, 0.005, False), (False, 0.05, False), (False, 0.0, False)])
def test_int8_loss_is_fatal_only_where_auto_would_serve_int8(kernels, drop, fatal):
    from export.parity import int8_verdict

    assert int8_verdict(drop, kernels)[0] is fatal


def test_int8_is_refused_from_a_float32_only_bundle(bundle_dir):
    with pytest.raises(BundleError, match="no int8 graphs.*--quantize int8"):
        Bundle(bundle_dir, precision="int8")


AVX2 = frozenset({"sse4_2", "avx", "avx2", "fma"})
VNNI = AVX2 | {"avx512f", "avx512_vnni"}
AMX = VNNI | {"amx_tile", "amx_int8", "amx_bf16"}


@pytest.mark.parametrize("requested,flags,arch,served", [
    ("auto", AVX2, "x86_64", "float32"),  # AVX2 only: int8 saturates and loses points
    ("auto", frozenset(), "x86_64", "float32"),  # flags unknown
    ("auto", VNNI, "x86_64", "int8"),
    ("auto", AMX, "x86_64", "int8"),
    ("auto", frozenset({"fp", "asimd", "asimddp"}), "aarch64", "float32"),  # another architecture
    ("float32", AMX, "x86_64", "float32"),
    ("int8", AVX2, "x86_64", "int8"),  # asked for: served, no check
])
def test_the_service_opens_the_precision_the_rule_picks(int8_dir, requested, flags, arch, served):
    bundle, choice = open_served(int8_dir, requested, "cpu", 1, flags, arch)
    assert bundle.precision == choice.precision == served
    assert choice.check == (requested == "auto" and served == "int8")
    if choice.check:
        assert "start-up check passed" in choice.reason


def test_auto_on_a_float32_only_bundle_serves_float32(bundle_dir):
    bundle, choice = open_served(bundle_dir, "auto", "cpu", 1, VNNI, "x86_64")
    assert bundle.precision == "float32" and "no int8 graphs" in choice.reason


def test_a_failing_start_up_check_falls_back_to_float32_and_says_so(int8_dir, tmp_path):
    """Shipped float32 outputs the int8 graphs do not reproduce (here: altered, the manifest's
    hash updated, as a bundle whose int8 kernels misbehave on the serving CPU would look)."""
    from export.bundle import write_arrays

    copy = tmp_path / "bundle"
    shutil.copytree(int8_dir, copy)
    m = load_manifest(copy)
    with np.load(copy / m.int8.check.file) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["condition"] = arrays["condition"] + 2.0 * (1 + np.abs(arrays["condition"]).max())
    write_arrays(copy / m.int8.check.file, arrays)
    write_manifest(copy, m.model_copy(update={"files": m.files | {m.int8.check.file: sha256_of(copy / m.int8.check.file)}}))
    bundle, choice = open_served(copy, "auto", "cpu", 1, VNNI, "x86_64")
    assert bundle.precision == choice.precision == "float32"
    assert "start-up check failed" in choice.reason and "condition" in choice.reason and "serving float32" in choice.reason


def test_cuda_is_refused_where_onnx_runtime_has_no_cuda_provider():
    assert providers("cpu", ["CPUExecutionProvider"]) == ["CPUExecutionProvider"]
    assert providers("cuda", ["CUDAExecutionProvider", "CPUExecutionProvider"]) == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    with pytest.raises(DeviceError, match="no CUDA execution provider.*serve-gpu"):
        providers("cuda", ["AzureExecutionProvider", "CPUExecutionProvider"])


# --- where the export writes: --out is replaced only when it is a bundle, and only by a
# bundle that passed its checks (export/bundle.py: check_out, staging_folder, install) -----


def contents(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder``, by its relative path: to compare a folder byte for byte."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def beside(out: Path) -> list[str]:
    """What an export left beside ``out`` (a staging folder, a bundle set aside)."""
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(out.name + ".export-"))


def refused(capsys, argv: list[str]) -> str:
    """The export's one-line refusal of ``argv``, with exit status 2, as ``python -m export``
    runs it (through model.cli)."""
    from model import cli

    with pytest.raises(SystemExit) as stop:
        cli.run(lambda: export_main(argv))
    err = capsys.readouterr().err.strip()
    assert stop.value.code == 2 and err and "\n" not in err, err
    return err


@pytest.mark.parametrize("case", ["own folder", "dot", "stray file", "a file"])
def test_out_that_is_not_a_bundle_is_refused_and_left_untouched(bundle_dir, tmp_path, monkeypatch, capsys, case):
    """``--out .`` in a checkout deleted the checkout: a folder that is neither empty nor a
    bundle is never replaced, nor is a bundle beside a file of someone else's, nor a file."""
    checkpoint = str(bundle_dir.parent / "model.pt")
    mine = tmp_path / "mine"
    if case == "stray file":
        shutil.copytree(bundle_dir, mine)
        (mine / "notes.txt").write_text("mine")
    elif case == "a file":
        mine = tmp_path / "mine.txt"
        mine.write_text("mine")
    else:
        (mine / "src").mkdir(parents=True)
        (mine / "README.md").write_text("a checkout")
        (mine / "src" / "code.py").write_text("print('mine')\n")
    before = contents(mine) if mine.is_dir() else mine.read_bytes()
    out = str(mine)
    if case == "dot":
        monkeypatch.chdir(mine)
        out = "."
    err = refused(capsys, ["--checkpoint", checkpoint, "--out", out, "--parity-samples", "6"])
    assert f"--out {out}: " in err and ("is a file" if case == "a file" else "refusing to replace") in err
    assert (contents(mine) if mine.is_dir() else mine.read_bytes()) == before
    assert beside(mine) == []


def test_a_failed_parity_leaves_the_previous_bundle_byte_for_byte(bundle_dir, tmp_path):
    """Parity fails for real (every difference measured against a tolerance no float32 graph
    meets): the bundle that was at --out is left as it was, the failed one nowhere."""
    out = tmp_path / "bundle"
    shutil.copytree(bundle_dir, out)
    before = contents(out)
    code = export_main(["--checkpoint", str(bundle_dir.parent / "model.pt"), "--out", str(out), "--parity-samples", "6",
                        "--parity-tolerance", "1e-12", "--version", "0.4.0"])  # another version: another manifest
    assert code == 1
    assert contents(out) == before and load_manifest(out).version == "0.3.0"
    assert beside(out) == []  # its staging folder removed
    report = report_of(out)
    assert not report["parity"]["passed"] and report["parity"]["tolerance"] == 1e-12 and report["installed"] is False


def test_a_successful_export_replaces_an_old_bundle(bundle_dir, tmp_path):
    """The old bundle is replaced by the new one (another version here), and what an
    interrupted export left beside it is cleaned up."""
    out = tmp_path / "bundle"
    shutil.copytree(bundle_dir, out)
    (tmp_path / "bundle.export-tmp-4242").mkdir()  # an export killed while writing
    (tmp_path / "bundle.export-tmp-4242" / "text.onnx").write_bytes(b"half")
    unrelated = tmp_path / "bundle-notes"  # not the export's: named otherwise
    unrelated.mkdir()
    assert export_main(["--checkpoint", str(bundle_dir.parent / "model.pt"), "--out", str(out), "--parity-samples", "6",
                        "--version", "0.4.0"]) == 0
    m = load_manifest(out)  # every file verifies against the new manifest
    assert m.version == "0.4.0" and {p.name for p in out.iterdir()} == set(m.files) | {"manifest.json"}
    old = load_manifest(bundle_dir).files
    assert m.files == old  # the same graphs: only the manifest's version differs
    assert beside(out) == [] and unrelated.is_dir() and report_of(out)["installed"] is True


def test_a_bundle_set_aside_by_an_export_killed_between_its_renames_is_put_back(bundle_dir, tmp_path):
    """``install`` moves the old bundle aside, renames the new one in and removes the old.
    Killed between the renames, no folder is at --out: the next export first puts the old
    bundle back (and drops the unfinished new one), so a failure after it leaves the old."""
    from export.bundle import check_out, install, staging_folder

    out = tmp_path / "bundle"
    shutil.copytree(bundle_dir, tmp_path / "bundle.export-old-4242")
    shutil.copytree(bundle_dir, tmp_path / "bundle.export-tmp-4242")
    target = check_out(out)
    staged = staging_folder(target)
    assert contents(out) == contents(bundle_dir) and beside(out) == [staged.name]
    (staged / "manifest.json").write_text("{}")  # whatever the new export writes
    install(staged, target)  # the old one aside, the new one in, the old one removed
    assert contents(out) == {"manifest.json": b"{}"} and beside(out) == []


@pytest.mark.parametrize("case", ["no checkpoint", "not a checkpoint", "no export-samples", "no evaluation", "report inside"])
def test_the_exports_user_mistakes_are_one_line_and_exit_2(bundle_dir, tmp_path, capsys, case):
    checkpoint, out = bundle_dir.parent / "model.pt", tmp_path / "bundle"
    extra: list[str] = []
    if case == "no checkpoint":
        checkpoint, named = tmp_path / "runs" / "model.pt", "no such file"
    elif case == "not a checkpoint":
        checkpoint, named = tmp_path / "model.pt", "not an LLGD weights file"
        checkpoint.write_text("not torch")
    elif case == "no export-samples":  # a run of real data whose samples were not kept beside its model.pt
        record = torch.load(checkpoint, map_location="cpu", weights_only=True)
        record["train_config"]["data"] |= {"source": "folder", "root": str(tmp_path / "photos")}
        checkpoint, named = tmp_path / "run" / "model.pt", "export-samples"
        checkpoint.parent.mkdir()
        torch.save(record, checkpoint)
    elif case == "no evaluation":
        extra, named = ["--evaluation", str(tmp_path / "evaluation.json")], "evaluation.json"
    else:
        extra, named = ["--report", str(out / "report.json")], "inside the bundle folder"
    err = refused(capsys, ["--checkpoint", str(checkpoint), "--out", str(out), *extra])
    assert named in err and not out.exists()
