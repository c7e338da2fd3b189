"""Print the content hashes of the fixed test splits (to record in dataset.py and docs/data.md).

    python -m model.data.synthetic
"""

from .dataset import REFERENCE_HASHES, SyntheticDataset


def main() -> None:
    for split in ("test_seen", "test_unseen"):
        ds = SyntheticDataset(split)
        digest = ds.content_hash()
        recorded = REFERENCE_HASHES.get(split)
        status = "matches the record" if recorded == (len(ds), digest) else f"recorded: {recorded}"
        print(f"{split}: {len(ds)} samples, seed {ds.seed}, {ds.image_size} px, sha256 {digest} ({status})")


if __name__ == "__main__":
    main()
