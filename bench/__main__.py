"""Run the whole benchmark suite and write docs/benchmarks.md.

    .venv/bin/python -m bench            # make bench: every table, about 3 minutes on 2 idle cores
    .venv/bin/python -m bench --quick    # fewer requests per row, for trying changes

Each table's JSON goes to bench/results/<name>.json; the Markdown (with the machine, the
command and the plots) to docs/benchmarks.md. It re-exports the bundle first when the
bundle is missing, from an older format, or not of the current models/default/model.pt.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from . import accuracy, concurrency, denoise, engines, floor, tuning
from .common import ROOT, machine, precision, save, training_jobs

DOCS = ROOT / "docs" / "benchmarks.md"
PLOTS = ROOT / "docs" / "benchmarks"


def fresh_bundle(bundle: Path, checkpoint: Path, evaluation: Path) -> str:
    """Export ``bundle`` (both precisions in one folder) again
    unless both are of ``checkpoint`` and of this software's format; returns what was done."""
    from core.manifest import FORMAT_VERSION, sha256_of

    manifest = bundle / "manifest.json"
    float32 = float32_of(bundle) / "manifest.json"
    digest = sha256_of(checkpoint)

    def current(path: Path) -> bool:
        m = json.loads(path.read_text()) if path.is_file() else {}
        return m.get("format_version") == FORMAT_VERSION and m.get("training", {}).get("checkpoint_sha256") == digest

    if current(manifest) and current(float32):
        return "up to date with models/default/model.pt"
    cmd = [sys.executable, "-m", "export", "--checkpoint", str(checkpoint), "--out", str(bundle), "--quantize", "int8"]
    if evaluation.is_file():
        cmd += ["--evaluation", str(evaluation)]
    print("re-exporting:", " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return "re-exported from models/default/model.pt at the start of this run"


def float32_of(bundle: Path) -> Path:
    """The bundle whose float32 graphs are measured: ``make bundle``'s one folder holds both
    precisions (the service picks one, LLGD_PRECISION; the benchmarks pin it)."""
    return bundle


def int8_of(bundle: Path) -> Path:
    """The bundle whose int8 graphs are measured: the same folder."""
    return bundle


def served(r: dict) -> str:
    """The label of the served bundle's rows in table 2."""
    return r["http"].get("label", "float32")


def lean(r: dict) -> list[dict]:
    """Table 2's rows from the lean client (``common.LeanClient``), which the targets read."""
    return [x for x in r["http"]["rows"] if x.get("client", "lean") == "lean"]


def check(value, limit, less: bool = True) -> str:
    if value is None:
        return "–"
    ok = value <= limit if less else value >= limit
    return "met" if ok else "**not met**"


def targets(r: dict) -> list[list[object]]:
    """The issue's targets against this run's figures."""
    http = {(x["steps"], x["prompt"]): x for x in lean(r) if x.get("bundle", "float32") == served(r)}
    rows = []
    by_bundle = {(x.get("bundle", "float32"), x["steps"], x["prompt"]): x for x in lean(r)}
    for bundle in (served(r), "float32") if served(r) != "float32" else ("float32",):
        for steps, prompt, limit in ((3, "new", 15.0), (10, "new", 18.0), (3, "seen", 10.0)):
            x = by_bundle.get((bundle, steps, prompt))
            if x:
                rows.append([f"HTTP p50, {steps} steps, {prompt} prompt ({bundle} bundle)", f"≤ {limit:g} ms", f"{x['p50']:.1f} ms",
                             check(x["p50"], limit)])
    for d in r["denoise"]["rows"]:
        limit = {1: 0.1, 64: 1.0}.get(d["hypotheses"])
        if limit:
            rows.append([f"denoise per step, K = {d['hypotheses']}", f"≤ {limit:g} ms", f"{d['per_step_ms']:.3f} ms", check(d["per_step_ms"], limit)])
    x = http.get((3, "seen"))
    if x:
        rest = x["p50"] - x["server_p50"]["encode"]
        rows.append(["all but the encoder, p50 (3 steps: HTTP p50 − encode p50)", "≤ 5 ms", f"{rest:.1f} ms", check(rest, 5.0)])
    whole = [e for e in r["engines"]["eager_vs_onnx"] if e["part"] == "model share (3 steps)" and e["threads"] == 1]
    if whole:
        rows.append(["ONNX Runtime vs torch eager (model share, 1 thread)", "≥ 1.5×", f"{whole[0]['ratio']:.2f}×", check(whole[0]["ratio"], 1.5, less=False)])
    default = r["concurrency"]["configs"][0]["rows"]
    eight = [c for c in default if c["clients"] == 8]
    if eight:
        c = eight[0]
        errors = c["requests"] - c["ok"]
        rows.append(["8 clients: throughput vs 1 client", "≥ 1.3×", f"{c['throughput_vs_1']:.2f}×", check(c["throughput_vs_1"], 1.3, less=False)])
        rows.append(["8 clients: p99 / p50", "≤ 4", f"{c['p99_over_p50']:.2f}", check(c["p99_over_p50"], 4.0)])
        rows.append(["8 clients: errors", "0", str(errors), "met" if errors == 0 else "**not met**"])
    for f in r["floor"]["rows"]:
        if f["part"] in ("text", "image+fusion", "encoder (text + image+fusion)"):
            rows.append([f"within 2× of its floor: {f['part']}", "≤ 2×", f"{f['measured_over_floor']:.2f}×", check(f["measured_over_floor"], 2.0)])
    return rows


def prose(doc: str, skip_first: bool = False) -> str:
    """A module docstring as Markdown: wrapped lines joined, list items kept on their own."""
    paragraphs = doc.strip().split("\n\n")[1 if skip_first else 0:]
    out = []
    for para in paragraphs:
        lines: list[str] = []
        for line in para.splitlines():
            text = line.strip()
            if text.startswith("- ") or not lines:
                lines.append(text)
            else:
                lines[-1] += " " + text
        out.append("\n".join(lines))
    text = "\n\n".join(out).replace("``", "`")
    if text.startswith("Table "):  # the section title says it already
        text = text.split(": ", 1)[1]
        text = text[0].upper() + text[1:]
    return text


def findings(r: dict) -> list[str]:
    """The closing note: what the tables say, with their numbers."""
    out = []
    http = {(x.get("bundle", "float32"), x["steps"], x["prompt"]): x for x in lean(r)}
    seen, new = http.get((served(r), 3, "seen")), http.get((served(r), 3, "new"))
    via_httpx = {x["prompt"]: x for x in r["http"]["rows"] if x.get("client") == "httpx"}
    if seen and new:
        out.append(f"**Text cache** (table 2, 3 steps): a seen prompt's encode stage takes {seen['server_p50']['encode']:.1f} ms "
                   f"against {new['server_p50']['encode']:.1f} ms for a new one, and the request {seen['p50']:.1f} ms against "
                   f"{new['p50']:.1f} ms at p50 ({new['p50'] / seen['p50']:.2f}×).")
        rest = {k: seen["server_p50"][k] for k in ("decode", "preprocess", "denoise")}
        out.append(f"**Everything but the encoder** (seen prompt, 3 steps, p50): decode {rest['decode']:.1f} ms, preprocess "
                   f"{rest['preprocess']:.1f}, denoise {rest['denoise']:.1f}, the server's other work (body parsing, queue, "
                   f"hand-off, JSON) {seen['server_other_p50']:.1f}, HTTP and the client outside the server "
                   f"{seen['outside_server_p50']:.1f}.")
        if "seen" in via_httpx:
            x = via_httpx["seen"]
            out.append(f"**The client** (seen prompt, 3 steps): httpx's p50 {x['p50']:.1f} ms against the lean client's "
                       f"{seen['p50']:.1f} ms ({x['outside_server_p50']:.1f} against {seen['outside_server_p50']:.1f} ms outside "
                       "the server): the rest of table 2 and the targets use the lean client.")
    f32 = http.get(("float32", 3, "new"))
    if new and f32 and served(r) != "float32":
        out.append(f"**int8 bundle** (table 2, new prompt, 3 steps): p50 {new['p50']:.1f} ms against {f32['p50']:.1f} ms for float32, "
                   f"encode {new['server_p50']['encode']:.1f} against {f32['server_p50']['encode']:.1f} ms; success in table 3.")
    for m in r["denoise"]["merge"]:
        if m["hypotheses"] == 16:
            out.append(f"**Merge on arrays** (16 hypotheses): {m['arrays_ms']:.2f} ms against {m['pairwise_ms']:.1f} ms pair by pair "
                       f"({m['ratio']:.0f}×), the same answer.")
    whole = {e["threads"]: e for e in r["engines"]["eager_vs_onnx"] if e["part"] == "model share (3 steps)"}
    if 1 in whole:
        out.append(f"**ONNX Runtime vs torch eager** (the model's share of a request, 1 thread): {whole[1]['onnx_ms']:.1f} ms against "
                   f"{whole[1]['torch_ms']:.1f} ms ({whole[1]['ratio']:.2f}×).")
    ts = r["tuning"]["threads_spinning"]
    if ts:
        best_alone = min(ts, key=lambda x: x["alone_ms"])
        best_two = max(ts, key=lambda x: x["two_streams_per_s"])
        out.append(f"**ONNX Runtime settings**: alone, the fastest is {best_alone['threads']} thread(s) with spinning "
                   f"{'on' if best_alone['spinning'] else 'off'} ({best_alone['alone_ms']:.1f} ms); for two requests at once, "
                   f"{best_two['threads']} thread(s) with spinning {'on' if best_two['spinning'] else 'off'} "
                   f"({best_two['two_streams_per_s']:.0f} req/s).")
    if ts and len(ts) == 4:
        one_off, one_on, two_off, two_on = ts
        out.append(f"**Defaults kept** (1 intra-op thread per request, spinning off): alone, 2 threads took {two_off['alone_ms']:.1f} ms "
                   f"against {one_off['alone_ms']:.1f} on 1, and two requests at once ran {two_off['two_streams_per_s']:.0f} req/s on 2 "
                   f"threads each against {one_off['two_streams_per_s']:.0f} on 1; spinning on changed 1 thread by "
                   f"{100 * (one_on['alone_ms'] / one_off['alone_ms'] - 1):+.0f}% alone and made 2 threads "
                   f"{two_off['two_streams_per_s'] / two_on['two_streams_per_s']:.1f}× slower for two streams.")
    cfgs = r["concurrency"]["configs"]
    if len(cfgs) == 2:
        d, w = cfgs[0]["rows"], cfgs[1]["rows"]
        out.append(f"**Concurrency** (table 4): one request at a time on 2 threads answers one client in {w[0]['p50']:.1f} ms p50 "
                   f"against {d[0]['p50']:.1f}, but peaks at {max(x['throughput_rps'] for x in w):.0f} req/s against "
                   f"{max(x['throughput_rps'] for x in d):.0f} for the default. (The async load generator's own cost makes its "
                   "one-client latency higher than table 2's.)")
    for f in r["floor"]["rows"]:
        out.append(f"**Floor, {f['part']}**: {f['measured_ms']:.2f} ms measured, {f['floor_ms']:.2f} ms floor ({f['bound']}-bound), "
                   f"{f['measured_over_floor']:.1f}×.")
    return ["- " + x for x in out]


def write_docs(r: dict, meta: dict) -> None:
    from .common import table

    PLOTS.mkdir(parents=True, exist_ok=True)
    accuracy.plot(r["accuracy"], PLOTS / "accuracy_latency.png")
    concurrency.plot(r["concurrency"], PLOTS / "concurrency.png")
    m = meta["machine"]
    shared = meta["training_jobs_start"] or meta["training_jobs_end"]
    lines = [
        "# Benchmarks",
        "",
        f"All five tables below come from **one run** of `{meta['command']}` ({meta['started']} UTC, {meta['seconds']:.0f} s), "
        "on the default model (`models/default/model.pt`, bundle `bundles/default`). JSON: `bench/results/`.",
        "",
        f"- Machine: {m['cpu']}, {m['cores']} cores ({', '.join(m['flags'])}); {m['os']}; Python {m['python']}, "
        f"ONNX Runtime {m['onnxruntime']}, numpy {m['numpy']}, torch {r['engines'].get('torch', '?')}.",
        "- CPU shared: " + ("**yes — a training job (`model.train`) was running during this run**, so every figure is "
                             "pessimistic." if shared else "no `model.train` process ran during this run."),
        f"- Bundle: {meta['bundle_state']}. Service settings: the defaults (`LLGD_MAX_CONCURRENCY=2`, 1 ONNX Runtime thread "
        "per request, `LLGD_HYPOTHESES=16`, `LLGD_TEXT_CACHE_SIZE=1024`), unless a table says otherwise.",
        "",
        "## Against the targets",
        "",
        table(["target (issue 8)", "target", "this run", ""], targets(r)),
        "",
        "## 1. Accuracy vs steps vs latency",
        "",
        "Success (%) on the fixed test splits from `models/default/evaluation.json` (`make evaluate`: 889 test_seen and "
        f"906 test_unseen samples{'; **that file is older than the model**' if meta['evaluation_stale'] else ''}); "
        "latency per request measured in this run, in process through the service's engine: decode a 640×480 JPEG, "
        "preprocess, encode with a new prompt each request (no cache help), 16 hypotheses sampled and merged, 1 thread. "
        "The teacher ODE (`sampler=ode`, the score network with Euler steps) stands in for the paper's slow diffusion "
        "baselines. The paper: 35 / 106 / 264 ms at 1 / 3 / 10 steps on an A100, 26 s for its 1000-step baseline.",
        "",
        accuracy.markdown(r["accuracy"]),
        "",
        "![accuracy vs latency](benchmarks/accuracy_latency.png)",
        "",
        "## 2. End-to-end latency over HTTP",
        "",
        "`python -m service` (uvicorn) on loopback, one client, a 640×480 JPEG "
        f"({r['http']['jpeg_bytes']} bytes), multipart, `num_grasps=1`; {r['http']['rows'][0]['requests']} timed requests "
        "per row after 10 warm-up ones. *seen*: the same prompt every request (the text cache answers); *new*: a prompt "
        "the service has not seen, every request (the text encoder runs). Stage columns are the medians of the server's "
        "own `timing_ms`; *total* is the server's whole time for the request; *server other* is total minus the four "
        "stages (parsing the body, the queue, the hand-off to a worker thread, the JSON); *outside server* is the "
        "client's time minus total (HTTP, loopback, the client). Every row names its precision: the default bundle "
        "`bundles/default` (`make bundle`, both precisions) served with `LLGD_PRECISION=int8` or `float32` pinned "
        f"(`auto` serves {r['http'].get('label', 'float32')} on this CPU). *lean*: one "
        "keep-alive HTTP/1.1 connection on a plain socket, the multipart body built by hand and the answer read by its "
        "Content-Length (`bench.common.LeanClient`), the cost of a client in C or of wrk, so the table measures the "
        "service; *httpx*: "
        "`httpx.Client` with keep-alive and its own multipart encoder, what a Python program built on httpx (such as "
        "this project's SDK) sees.",
        "",
        __import__("bench.http_latency", fromlist=["markdown"]).markdown(r["http"]),
        "",
        "### The denoise stage, and the merge before and after",
        "",
        prose(denoise.__doc__),
        "",
        denoise.markdown(r["denoise"]),
        "",
        "## 3. torch eager vs ONNX Runtime, float32 vs int8",
        "",
        prose(engines.__doc__) + " Same inputs on both sides, timed interleaved; "
        "torch and ONNX Runtime get the same thread count.",
        "",
        engines.markdown(r["engines"]),
        "",
        "int8: the export's `--quantize int8` (docs/export.md: MiniLM's MatMul/Gemm weights dynamically, the image "
        f"encoder's convolutions statically, calibrated on training samples); success on {r['engines']['float32_vs_int8'][0]['samples'] if r['engines']['float32_vs_int8'] else 0} "
        "evaluation samples (half per test split) with the same noise, one hypothesis each.",
        "",
        "### ONNX Runtime settings",
        "",
        prose(tuning.__doc__),
        "",
        tuning.markdown(r["tuning"]),
        "",
        "## 4. Throughput and latency vs concurrency",
        "",
        prose(concurrency.__doc__) + f" At most {r['concurrency']['requests_max']} requests or "
        f"{r['concurrency']['seconds_max']:g} s per level, after 10 warm-up requests. The load generator shares the 2 cores "
        "with the service.",
        "",
        concurrency.markdown(r["concurrency"]),
        "",
        "![throughput and latency vs concurrency](benchmarks/concurrency.png)",
        "",
        "## 5. The floor",
        "",
        prose(floor.__doc__),
        "",
        floor.markdown(r["floor"]),
        "",
        "## Closing note",
        "",
        f"From this one run of `{meta['command']}`:",
        "",
        *findings(r),
        "",
    ]
    DOCS.write_text("\n".join(lines) + (meta.get("notes") or ""))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bundle", type=Path, default=ROOT / "bundles" / "default")
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "models" / "default" / "model.pt")
    parser.add_argument("--evaluation", type=Path, default=ROOT / "models" / "default" / "evaluation.json")
    parser.add_argument("--quick", action="store_true", help="fewer requests per row (numbers for trying, not for the docs)")
    parser.add_argument("--no-docs", action="store_true", help="write the JSON only")
    parser.add_argument("--docs-only", action="store_true", help="write docs/benchmarks.md again from bench/results/")
    args = parser.parse_args(argv)
    if args.docs_only:
        from .common import RESULTS

        names = ("accuracy", "http", "denoise", "engines", "tuning", "concurrency", "floor")
        results = {n: json.loads((RESULTS / f"{n}.json").read_text()) for n in names}
        write_docs(results, json.loads((RESULTS / "run.json").read_text()))
        return 0
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    q = args.quick
    started = datetime.now(timezone.utc)
    t0 = time.perf_counter()
    meta = {"command": "make bench" + (" (--quick)" if q else ""), "started": started.strftime("%Y-%m-%d %H:%M"),
            "machine": machine(), "training_jobs_start": training_jobs()}
    meta["bundle_state"] = fresh_bundle(args.bundle, args.checkpoint, args.evaluation)
    meta["evaluation_stale"] = args.evaluation.stat().st_mtime < args.checkpoint.stat().st_mtime
    float32 = float32_of(args.bundle)
    steps = [
        ("accuracy", lambda: accuracy.run(args.bundle, args.evaluation, requests=10 if q else 40)),
        ("http", lambda: __import__("bench.http_latency", fromlist=["run"]).run(
            args.bundle, requests=30 if q else 120, label=precision(args.bundle),
            also={other: args.bundle for other in ("float32", "int8") if other != precision(args.bundle)
                  and (other == "float32" or json.loads((args.bundle / "manifest.json").read_text()).get("int8"))},
            also_steps=(3, 10))),
        ("denoise", lambda: denoise.run(args.bundle, repeats=10 if q else 40)),
        ("engines", lambda: engines.run(float32, int8_of(args.bundle), args.checkpoint, repeats=15 if q else 60, samples=40 if q else 1800)),
        ("tuning", lambda: tuning.run(args.bundle, repeats=15 if q else 40, seconds=2.0 if q else 4.0)),
        ("concurrency", lambda: concurrency.run(args.bundle, requests=100 if q else 400, seconds=3.0 if q else 6.0)),
        ("floor", lambda: floor.run(float32, args.checkpoint, repeats=20 if q else 60)),
    ]
    results = {}
    for name, fn in steps:
        t = time.perf_counter()
        log(f"bench: {name} ...")
        results[name] = fn()
        results[name]["seconds"] = time.perf_counter() - t
        save(name, results[name])
        log(f"bench: {name} took {results[name]['seconds']:.0f} s")
    meta["training_jobs_end"] = training_jobs()
    meta["seconds"] = time.perf_counter() - t0
    save("run", meta | {"targets": targets(results)})
    if not args.no_docs:
        write_docs(results, meta)
        log(f"wrote {DOCS.relative_to(ROOT)}")
    print(json.dumps({"seconds": meta["seconds"], "targets": targets(results)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
