"""A dataset that stops with an error at one sample: an interrupted pack, for the tests that
resume one (tests/model/test_shards.py, test_corrupt_files.py)."""


class FailsAt:
    """A dataset that stops with an error at sample ``at``: an interrupted pack."""

    def __init__(self, dataset, at: int) -> None:
        self.dataset, self.at = dataset, at

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int):
        if i == self.at:
            raise RuntimeError("interrupted")
        return self.dataset[i]
