"""Run by tests/model/test_shards.py under torchrun: this gloo process's stream, read by 2
DataLoader workers, records which samples each worker drew (rank<r>.json in argv[2])."""

import json
import sys
from pathlib import Path

import torch.distributed as dist

from model.stream import ShardStream, loader

if __name__ == "__main__":
    folder, out = Path(sys.argv[1]), Path(sys.argv[2])
    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    stream = ShardStream(folder, 8, 0.0, [0], rank, world)
    seen: dict[int, set] = {0: set(), 1: set()}
    for j, batch in zip(range(200), loader(stream, 2, pin_memory=False)):
        seen[j % 2].update(batch["index"].tolist())  # the loader takes its workers' batches in turn
    out.mkdir(exist_ok=True)
    (out / f"rank{rank}.json").write_text(json.dumps({w: sorted(s) for w, s in seen.items()}))
    dist.barrier()
    dist.destroy_process_group()
