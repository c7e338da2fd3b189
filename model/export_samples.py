"""The samples of a run's own source that the export checks its bundle on (up to 1,000, about
6 MB, and 64 for int8 calibration), kept
in the run's folder so that ``python -m export`` needs the run folder and nothing else (a
Docker build exports without the dataset).

``<run>/export-samples/`` holds two folder datasets (``model/data/folder.py``) at the model's
input size: ``check/``, validation samples with the target present (never trained on:
parity and the int8 check), and ``calibration/``, training samples (static int8
calibration). Two folders, not two splits of one: a validation object's image may also
show a training object (Grasp-Anything's keys are objects).
``model.train`` and ``model.refit`` write it. The synthetic source draws its scenes rather
than reading them, so for a synthetic run without the folder (the committed default model,
trained before it existed) the export draws the same samples again (:func:`chosen`).
"""

from __future__ import annotations

import itertools
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Iterable

from .data.folder import LABELS_FILE, FolderDataset, write_folder
from .data.sample import CorruptFile
from .pipeline import at_input_size

FOLDER = "export-samples"
CHECK_SAMPLES = 1000  # validation samples, target present: parity and the int8 check (a point of success is ~10 of them)
CALIBRATION_SAMPLES = 64  # training samples whose activations set the static int8 ranges
SPLIT = "test"  # every line of both folders


def chosen(train, val_samples: Iterable, input_size: int, count: int = CHECK_SAMPLES) -> tuple[list, list]:
    """(check samples, calibration samples): the first ``count`` (at most CHECK_SAMPLES)
    validation samples with the target present, and the first CALIBRATION_SAMPLES training
    samples whose files read (a corrupt one is skipped, as the pack skips it), at the model's
    input size. ``val_samples`` is read only as far as needed."""
    present = (replace(at_input_size(s, input_size), meta={}) for s in val_samples if s.present)
    check = list(itertools.islice(present, min(count, CHECK_SAMPLES)))
    calibration = []
    for i in range(len(train)):
        try:
            sample = train[i]
        except CorruptFile:  # the pack skipped it (model/trainset.py, which names it): so do these
            continue
        calibration.append(replace(at_input_size(sample, input_size), meta={"present": sample.present}))
        if len(calibration) == CALIBRATION_SAMPLES:
            break
    if not check:
        raise ValueError("no validation sample has its target present, and the export checks a bundle on them: "
                         "label more images with the target present, or name validation keys of your own "
                         "(data.splits_dir and data.val_split)")
    return check, calibration


def write(run: Path, train, val_samples: Iterable, input_size: int, log=print) -> Path:
    """Store :func:`chosen` of the run's source in ``run/export-samples``."""
    check, calibration = chosen(train, val_samples, input_size)
    out = Path(run) / FOLDER
    if out.exists():
        shutil.rmtree(out)
    for name, samples in (("check", check), ("calibration", calibration)):
        write_folder(out / name, samples, split_of=lambda s: SPLIT)
    log(f"export samples: {len(check)} validation and {len(calibration)} training samples in {out}")
    return out


def read(model_dir: Path, train_config: dict, count: int = CHECK_SAMPLES) -> tuple[list, list]:
    """(the first ``count`` check samples, the calibration samples) of the ``model.pt`` in
    ``model_dir``, whose record's ``train_config`` is given: the stored ones, or a synthetic
    run's drawn again (only as many as asked for)."""
    from .config import TrainConfig
    from .data.sources import SYNTHETIC
    from .trainset import training_source

    folder = Path(model_dir) / FOLDER
    if (folder / "calibration" / LABELS_FILE).exists():  # written last
        check = FolderDataset(folder / "check", SPLIT)
        return [check[i] for i in range(min(count, len(check)))], list(FolderDataset(folder / "calibration", SPLIT))
    cfg = TrainConfig.from_dict(train_config)
    if cfg.data.source != SYNTHETIC:
        raise FileNotFoundError(
            f"{folder} is missing: model.train stores there the samples of its {cfg.data.source} data that the export "
            "checks a bundle on; export the run folder model.train wrote, with export-samples/ beside model.pt"
        )
    _, source, validation = training_source(cfg)
    return chosen(source, validation(), cfg.model.input_size, count)
