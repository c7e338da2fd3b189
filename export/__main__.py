"""Export a trained LLGD model as a model bundle, and prove it equal to the original.

    python -m export --checkpoint models/default/model.pt --out bundles/default [--quantize int8]

The bundle holds only what follows from the checkpoint and the code, so two exports of one
checkpoint on one machine are the same bytes: no time, no measurement. What the export
measures goes to a report beside it, ``<out>.report.json`` (``--report``), which is no part
of the bundle: the parity of ONNX Runtime against torch (random inputs, real samples, and
the success decisions of 200 validation samples at 1 and 3 steps with the same noise;
the export fails if any check fails), file sizes and, with ``--quantize int8``, the int8
check below.

``--out`` is a new folder, an empty one or a bundle to replace; anything else is refused
(``export.bundle.check_out``). The bundle is written beside it and renamed into place only
once every check passed, so a failed export leaves the bundle that was there, or none
(``export.bundle.staging_folder`` and ``install``; docs/export.md).

Every sample it checks on is the run's own, stored by ``model.train`` beside the
``model.pt`` (``export-samples/``, model/export_samples.py), so the export needs the run
folder and nothing else, whatever the data source; the bundle is named ``llgd-<source>``.

``--quantize int8`` adds the int8 text and encoder graphs to the same folder (beside the
float32 ones; the small step graphs stay float32), with a few fixed encoder inputs and their
float32 outputs for the service's start-up check. Which precision is served is chosen where
the service runs, by rule (``core.precision``, LLGD_PRECISION). The export measures int8's
success against float32 on the run's validation samples at 1, 3 and 10 steps and records it with this
CPU's instruction set; it fails only where this CPU is one on which ``auto`` serves int8
(VNNI or AMX) and int8 loses more than a point there.
"""


from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

from core.manifest import load_manifest, sha256_of, write_manifest

from model import cli
from model.export_samples import CHECK_SAMPLES

from .bundle import build_manifest, check_out, export_graphs, install, staging_folder, write_report, write_tokenizer
from .parity import MAX_INT8_LOSS, STARTUP_CHECK_SAMPLES, TOLERANCE, add_int8, check_int8, check_parity


def main(argv: list[str] | None = None) -> int:
    parser = cli.Parser(prog="python -m export", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a model.pt written by model.train")
    parser.add_argument("--out", required=True, type=Path,
                        help="the bundle folder to write: new, empty, or a bundle, replaced only once the new one passed its checks")
    parser.add_argument("--report", type=Path, help="where the export's measurements go (default: <out>.report.json, beside the bundle)")
    parser.add_argument("--evaluation", type=Path, help="evaluation JSON to record in the manifest")
    parser.add_argument("--parity-samples", type=int, default=200, help="validation samples of the float32 parity check")
    parser.add_argument("--int8-samples", type=int, default=CHECK_SAMPLES,
                        help=f"validation samples int8 is measured on against float32 (at most the run's {CHECK_SAMPLES})")
    parser.add_argument("--quantize", choices=["int8"], help="also write the int8 text and encoder graphs into the bundle (the service chooses, LLGD_PRECISION)")
    parser.add_argument("--version", default="0.3.0", help="the model's version in the manifest")
    parser.add_argument("--parity-tolerance", type=float, default=TOLERANCE,
                        help=f"the largest difference parity allows (default {TOLERANCE}; it may only be tightened)")
    args = parser.parse_args(argv)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731

    import torch

    with torch.no_grad():  # scoped: a caller in the same process (the tests) keeps autograd
        return _export(args, log)


def _export(args, log) -> int:
    from model import export_samples
    from model.config import TrainConfig
    from model.towers import TextTower
    from model.train import load_weights

    start = time.perf_counter()
    # Everything a user can get wrong is checked before anything is written: each is a
    # cli.UserError (or a type model.cli counts as one), one line and exit status 2.
    target = check_out(args.out)
    report_path = (args.report or target.with_name(target.name + ".report.json")).resolve()
    if report_path.is_relative_to(target):
        raise cli.UserError(f"--report {args.report}: inside the bundle folder; the report goes beside it (its bytes vary between runs)")
    if not 0 < args.parity_tolerance <= TOLERANCE:
        raise cli.UserError(f"--parity-tolerance {args.parity_tolerance}: must be above 0 and at most {TOLERANCE}")
    if args.parity_samples < 1:
        raise cli.UserError(f"--parity-samples {args.parity_samples}: at least 1")
    evaluation = {}
    if args.evaluation:  # the headline numbers of model.evaluate's JSON
        try:
            full = json.loads(args.evaluation.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise cli.UserError(f"--evaluation {args.evaluation}: not readable as model.evaluate's JSON ({cli.one_line(exc)}); "
                                "run model.evaluate first") from None
        evaluation = {k: full[k] for k in ("summary", "presence", "by_part", "by_kind") if k in full}
    if not Path(args.checkpoint).is_file():
        raise cli.UserError(f"--checkpoint {args.checkpoint}: no such file; give a model.pt written by model.train")
    # not a weights file, a tower's folder gone or holding other weights: refused in one line
    model, time_points, record = load_weights(args.checkpoint)
    if model.objective != "consistency":
        raise cli.UserError(f"--checkpoint {args.checkpoint} is a {model.objective} model; only consistency models are served")
    data = TrainConfig.from_dict(record["train_config"]).data
    try:  # a run folder without its samples
        needed = max(args.parity_samples, args.int8_samples if args.quantize else 0, STARTUP_CHECK_SAMPLES)
        check, calibration = export_samples.read(Path(args.checkpoint).parent, record["train_config"], needed)
    except FileNotFoundError as exc:
        raise cli.UserError(str(exc)) from None
    text = TextTower(model.cfg.text_encoder)  # its folder must be where the run found it (a TowerError if not)

    # Written beside --out and moved into place only once every check passed: a failed
    # export leaves the bundle that was there (or none), never a wrong one to be served.
    try:
        staged = staging_folder(target, log)
    except OSError as exc:
        raise cli.UserError(f"--out {args.out}: cannot write beside it in {target.parent} ({cli.one_line(exc)}); "
                            "the bundle is written there first") from None
    try:  # install() raises OutError where --out became a folder it may not replace meanwhile
        return _write_and_check(args, log, start, model, time_points, record, data, check, calibration, text, evaluation,
                                staged, target, report_path)
    finally:
        if staged.exists():  # failed, or stopped by an exception: nothing of it is kept
            shutil.rmtree(staged)


def _write_and_check(args, log, start, model, time_points, record, data, check, calibration, text, evaluation,
                     out: Path, target: Path, report_path: Path) -> int:
    """Write the bundle into ``out`` (the staging folder), check it, and install it at
    ``target`` if every check passed; 0 if it did, 1 if not."""
    from model.data.sources import describe

    log(f"exporting {args.checkpoint} to {target} (written in {out.name} first)")
    export_graphs(model, text, out)
    write_tokenizer(out, text)
    training = {k: record.get(k) for k in ("steps", "train_minutes", "hardware")} | {
        "data": describe(data), "checkpoint_sha256": sha256_of(Path(args.checkpoint)),
    }
    if "refit" in record:  # stage 2 (model.refit): the heads trained further on the frozen encoder
        training |= {"refit_steps": record["refit"]["steps"], "refit_minutes": record["refit"]["minutes"]}
    name = f"llgd-{data.source}"
    write_manifest(out, build_manifest(model, text, time_points, out, training, evaluation, args.version, name=name))

    log(f"checking parity on random inputs and {args.parity_samples} evaluation samples")
    report: dict = {"bundle": str(args.out), "checkpoint": str(args.checkpoint)}
    report["parity"] = parity = check_parity(model, text, out, check[:args.parity_samples], log, args.parity_tolerance)
    if parity["passed"] and args.quantize:
        log("quantizing the text and encoder graphs to int8 (into the same bundle)")
        int8 = add_int8(out, check, calibration)
        write_manifest(out, build_manifest(model, text, time_points, out, training, evaluation, args.version, int8, name=name))
        log(f"measuring int8 against float32 on {min(args.int8_samples, len(check))} validation samples")
        report["int8"] = check_int8(out, check[:args.int8_samples], log)
    load_manifest(out)  # the written bundle verifies
    report["sizes"] = {p.name: p.stat().st_size for p in sorted(out.iterdir())}
    passed = parity["passed"] and not report.get("int8", {}).get("fatal", False)
    if passed:
        install(out, target)
    report["installed"] = passed  # a failed export's report: the bundle at --out is not the one measured
    report["export_seconds"] = round(time.perf_counter() - start, 1)
    write_report(report_path, report)
    log("files: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in report["sizes"].items()))
    log(f"export took {report['export_seconds']:.1f} s; its measurements are in {report_path} (not part of the bundle)")
    kept = f"the bundle at {target} is as it was" if target.exists() else f"no bundle was written at {target}"
    if not parity["passed"]:
        log(f"PARITY FAILED (tolerance {args.parity_tolerance}): {json.dumps(parity)}")
        log(f"nothing installed: {kept}")
        return 1
    if "int8" in report:
        i8 = report["int8"]
        log(f"int8: success {100 * i8['mean_success_drop']:.1f} points lower than float32 on {i8['samples']} samples, "
            f"measured on {i8['cpu']['instruction_set']}; {i8['verdict']}")
        if i8["fatal"]:
            log(f"INT8 FAILED: on this CPU ({i8['cpu']['instruction_set']}) LLGD_PRECISION=auto serves int8, and int8 loses "
                f"more than {100 * MAX_INT8_LOSS:.0f} point of success there")
            log(f"nothing installed: {kept}")
            return 1
    print(json.dumps({"bundle": str(args.out), "report": str(report_path), "files": load_manifest(target).files}, indent=2))
    return 0


if __name__ == "__main__":
    # a user's mistake is one line and exit status 2 (model.cli); a failed check exits 1
    cli.run(lambda: sys.exit(main()))
