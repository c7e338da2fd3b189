"""Does memory stay flat as the training set grows? The packer and a training process on
synthetic scenes written in the Grasp-Anything++ layout, at two sizes (5,000 and 50,000
scenes by default): the packer's throughput and the anonymous memory (RssAnon: what the
processes hold themselves, not the page cache) of its main process and its workers, then a
training step's rate and the RssAnon of the trainer and its DataLoader worker, and the
samples a second one reader makes into batches (what one loader worker can feed a GPU).

    .venv/bin/python -m bench.shards_scale                       # 5,000 and 50,000 scenes (~25 min on 2 cores)
    .venv/bin/python -m bench.shards_scale --scenes 500 2000 --steps 10   # a quick look

Each command runs as its own process, sampled every 0.1 s from /proc (every descendant
too); a copy or a pack that exists is reused, so a rerun measures only the training. Run it
on an otherwise idle machine: the rates are only comparable within one run. Prints a table
and writes it, with every figure, to ``--out`` (bench/results/shards_scale.json).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from .common import cpu_flags, cpu_model, descendants

PY = sys.executable
TRAIN_KEYS = ["max_minutes=100000", "eval_every_minutes=100000", "checkpoint_every_minutes=100000", "log_every=5",
              "tune_steps=1"]  # the time points are not what is measured


def _rss_anon_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("RssAnon:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def measured(args: list[str], log: Path) -> dict:
    """Run ``args``, appending its output to ``log``; (wall seconds, the main process's peak
    RssAnon and the largest peak among its descendants, MiB)."""
    print(f"$ {' '.join(args)}  (log: {log})", flush=True)
    peaks: dict[int, int] = {}
    start = time.perf_counter()
    with open(log, "a") as f:
        proc = subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT)
        while proc.poll() is None:
            for pid in [proc.pid] + descendants(proc.pid):
                kib = _rss_anon_kib(pid)
                if kib is not None:
                    peaks[pid] = max(peaks.get(pid, 0), kib)
            time.sleep(0.1)
    if proc.returncode:
        sys.exit(f"{args[2]} failed ({proc.returncode}): see {log}")
    workers = [v for pid, v in peaks.items() if pid != proc.pid]
    return {"seconds": round(time.perf_counter() - start, 1), "main_rss_anon_mib": round(peaks.get(proc.pid, 0) / 1024, 1),
            "worker_rss_anon_mib": round(max(workers, default=0) / 1024, 1), "workers_seen": len(workers)}


def step_rate(run: Path, skip: int) -> float:
    """Steps a second over the logged steps after the first ``skip`` (warm-up: kernels built)."""
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r.get("kind") == "train" and r["step"] > skip]
    (a, b) = rows[0], rows[-1]
    return (b["step"] - a["step"]) / (60 * (b["minutes"] - a["minutes"]))


def read_rate(folder: Path, batch_size: int = 64, batches: int = 40) -> float:
    """Samples a second one reader draws and makes into batches (``model.stream``, in this
    process, no model): what one DataLoader worker can feed a trainer, here."""
    from model.stream import ShardStream

    stream = iter(ShardStream(folder, batch_size, 0.3, [0]))
    next(stream)  # opens the shards
    start = time.perf_counter()
    for _ in range(batches):
        next(stream)
    return batches * batch_size / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, nargs="+", default=[5_000, 50_000])
    parser.add_argument("--steps", type=int, default=60, help="training steps at each size")
    parser.add_argument("--work", type=Path, default=Path("runs/shards-scale"), help="copies, packs and runs go here")
    parser.add_argument("--out", type=Path, default=Path("bench/results/shards_scale.json"))
    args = parser.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in args.scenes:
        copy, cache, run = args.work / f"copy-{n}", args.work / "cache", args.work / f"run-{n}"
        if not (copy / "splits" / "test_unseen.txt").exists():
            if copy.exists():
                sys.exit(f"{copy} is a half-written copy: remove it and run again")
            subprocess.run([PY, "-m", "model.data.synthetic.copy", "--layout", "grasp-anything++", "--out", str(copy),
                            "--train", str(n), "--val", "200", "--test", "10"], check=True)
        source = ["data.source=grasp-anything++", f"data.root={copy / 'images'}", f"data.annotations_root={copy / 'annotations'}",
                  f"data.splits_dir={copy / 'splits'}", "data.val_split=val", f"cache_dir={cache}"]
        sets = lambda keys: [a for kv in keys for a in ("--set", kv)]  # noqa: E731
        began = time.time()
        packed = measured([PY, "-m", "model.trainset", *sets(source)], args.work / f"pack-{n}.log")
        folder = Path((args.work / f"pack-{n}.log").read_text().strip().splitlines()[-1])
        index = json.loads((folder / "index.json").read_text())
        disk = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
        if run.exists():
            subprocess.run(["rm", "-rf", str(run)], check=True)
        trained = measured([PY, "-m", "model.train", *sets(source + TRAIN_KEYS + [f"max_steps={args.steps}", f"run_dir={run}"])],
                           args.work / f"train-{n}.log")
        rows.append({"scenes": n, "samples": index["samples"], "pack_disk_mib": round(disk / 2**20, 1), "pack": packed,
                     # a pack made by an earlier run is reused, and its rate not measured
                     "pack_samples_per_s": round(index["samples"] / packed["seconds"], 1)
                     if (folder / "index.json").stat().st_mtime >= began else None,
                     "train": trained, "steps_per_s": round(step_rate(run, args.steps // 4), 3),
                     "reader_samples_per_s": round(read_rate(folder), 1)})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # the CPU decides the step rate (an AMX Xeon trains ~3x faster than an AVX2 EPYC: docs/model.md)
    args.out.write_text(json.dumps({"rows": rows, "steps": args.steps, "cpu": cpu_model(), "flags": cpu_flags(),
                                    "cores": len(os.sched_getaffinity(0))}, indent=1))
    print(f"{'scenes':>8} {'samples':>8} {'disk MiB':>9} {'pack/s':>7} {'pack main':>10} {'pack worker':>12} "
          f"{'steps/s':>8} {'train main':>11} {'loader':>7} {'read/s':>7}   (RssAnon peaks, MiB)")
    for r in rows:
        rate = f"{r['pack_samples_per_s']:7.1f}" if r["pack_samples_per_s"] else "  (was)"
        print(f"{r['scenes']:8d} {r['samples']:8d} {r['pack_disk_mib']:9.1f} {rate} {r['pack']['main_rss_anon_mib']:10.1f} "
              f"{r['pack']['worker_rss_anon_mib']:12.1f} {r['steps_per_s']:8.3f} {r['train']['main_rss_anon_mib']:11.1f} "
              f"{r['train']['worker_rss_anon_mib']:7.1f} {r['reader_samples_per_s']:7.0f}")
    if len(rows) > 1:
        a, b = rows[0], rows[-1]
        for what, key in (("packer main", ("pack", "main_rss_anon_mib")), ("packer worker", ("pack", "worker_rss_anon_mib")),
                          ("trainer", ("train", "main_rss_anon_mib")), ("loader worker", ("train", "worker_rss_anon_mib"))):
            x, y = a[key[0]][key[1]], b[key[0]][key[1]]
            if x and y:  # a reused pack starts no packing workers
                print(f"{what}: {y / x - 1:+.1%} from {a['scenes']} to {b['scenes']} scenes")


if __name__ == "__main__":
    main()
