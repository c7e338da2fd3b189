"""Export a trained LLGD model as a model bundle, and prove it equal to the original.

    python -m export --checkpoint models/default/model.pt --out bundles/default [--quantize int8]

The parity report (ONNX Runtime against torch, on random inputs and on real samples, and
the success decisions of 200 evaluation samples at 1 and 3 steps with the same noise) is
printed and stored in the manifest; the export fails if any check fails.

With ``--quantize int8`` the float32 bundle is written as ``<out>-float32``, quantized to int8
and the two measured against each other on this machine (success and the encoder's latency,
``export.parity.quantize_bundle``). ``--out`` gets the bundle to serve: the int8 one when it
holds (loses at most a point of success and is faster), else a copy of the float32 one, with
the int8 one kept as ``<out>-int8``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from core.manifest import load_manifest, sha256_of, write_manifest

from .bundle import build_manifest, export_graphs, fresh_folder, place_served, write_tokenizer
from .parity import TOLERANCE, check_parity, quantize_bundle


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a model.pt written by model.train")
    parser.add_argument("--out", required=True, type=Path, help="the bundle folder to write (replaced)")
    parser.add_argument("--evaluation", type=Path, help="evaluation JSON to record in the manifest")
    parser.add_argument("--parity-samples", type=int, default=200, help="test samples of the float32 parity check")
    parser.add_argument("--int8-samples", type=int, default=1800, help="test samples int8 is measured on against float32")
    parser.add_argument("--quantize", choices=["int8"], help="also quantize to int8 and serve it at --out if it holds here (else float32); float32 at <out>-float32")
    parser.add_argument("--version", default="0.3.0", help="the model's version in the manifest")
    args = parser.parse_args(argv)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731

    import torch

    with torch.no_grad():  # scoped: a caller in the same process (the tests) keeps autograd
        return _export(args, parser, log)


def _export(args, parser, log) -> int:
    from model.text import MAX_TOKENS, TextEncoder
    from model.train import load_weights

    start = time.perf_counter()
    model, time_points, record = load_weights(args.checkpoint)
    if model.objective != "consistency":
        parser.error(f"{args.checkpoint} is a {model.objective} model; only consistency models are served")
    text = TextEncoder()
    out = fresh_folder(args.out.with_name(args.out.name + "-float32") if args.quantize else args.out)
    log(f"exporting {args.checkpoint} to {out}")
    export_graphs(model, text, out)
    write_tokenizer(out, MAX_TOKENS)
    training = {k: record.get(k) for k in ("steps", "train_minutes", "hardware")} | {
        "data": "synthetic-v1 (model/data/synthetic)", "checkpoint_sha256": sha256_of(Path(args.checkpoint)),
    }
    if "refit" in record:  # stage 2 (model.refit): the heads trained further on the frozen encoder
        training |= {"refit_steps": record["refit"]["steps"], "refit_minutes": record["refit"]["minutes"]}
    evaluation = {}
    if args.evaluation:  # the headline numbers of model.evaluate's JSON
        full = json.loads(args.evaluation.read_text())
        evaluation = {k: full[k] for k in ("summary", "presence", "by_part", "by_kind") if k in full}
    write_manifest(out, build_manifest(model, time_points, out, training, evaluation, {}, args.version))

    log(f"checking parity on random inputs and {args.parity_samples} evaluation samples")
    parity = check_parity(model, text, out, args.parity_samples, log)
    write_manifest(out, build_manifest(model, time_points, out, training, evaluation, parity, args.version))
    load_manifest(out)  # the written bundle verifies
    sizes = {p.name: p.stat().st_size for p in sorted(out.iterdir())}
    log("files: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in sizes.items()))
    log(f"export took {time.perf_counter() - start:.1f} s")
    if not parity["passed"]:
        log(f"PARITY FAILED (tolerance {TOLERANCE}): {json.dumps(parity)}")
        return 1

    served = {"bundle": str(args.out), "precision": "float32"}
    if args.quantize:
        int8 = args.out.with_name(args.out.name + "-int8")
        log(f"quantizing to int8 and measuring it against float32 on {args.int8_samples} test samples")
        report = quantize_bundle(model, out, int8, args.int8_samples, log)
        log(json.dumps(report, indent=2))
        served["precision"] = place_served(out, int8, args.out, report["holds"])
        verdict = "holds" if report["holds"] else "does not hold on this machine (docs/export.md)"
        log(f"int8 {verdict}: success {100 * report['mean_success_drop']:.1f} points lower on {report['samples']} samples, "
            f"encoder {report['speedup']:.2f}x as fast; serving {served['precision']} at {args.out}"
            + ("" if report["holds"] else f", the int8 bundle is kept at {int8}"))
        sizes = {p.name: p.stat().st_size for p in sorted(args.out.iterdir())}
    print(json.dumps(served | {"float32": str(out), "parity": parity, "sizes": sizes}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
