"""The training configuration: every default in one place, overridable from a JSON file
(``--config run.json``) and from the command line (``--set lr=3e-4 --set model.dim=64``)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from .cli import ConfigError
from .data.sources import SYNTHETIC, DataConfig
from .networks import ModelConfig
from .trainset import MAX_CORRUPT

GRASP_DRAWS = ("coupled", "selective", "uniform")
GPU_PRECISIONS = ("bf16", "fp16", "float32")


@dataclass
class TrainConfig:
    run_dir: str = "runs/default"
    objective: str = "consistency"  # or "regression" (the direct-regression baseline)
    model: ModelConfig = field(default_factory=ModelConfig)
    # the noise schedule and the paper's discretisation (core/schedule.py)
    T: float = 1000.0
    eps: float = 1.0
    N: int = 2000
    beta_min: float = 1e-4
    beta_max: float = 0.02
    sigma_data: float = 0.5
    # the data source (``data.source``, ``data.root``, ...: model/data/sources.py); the
    # synthetic source's own keys follow: a packed training set, a validation set of other seeds
    data: DataConfig = field(default_factory=DataConfig)
    train_samples: int = 160_000
    train_seed: int = 0
    val_samples: int = 1000  # also the set the time points are tuned on
    val_seed: int = 7_000_001
    cache_dir: str = "cache"  # packs (model/trainset.py) go here
    data_workers: int = 2  # processes that pack
    shard_samples: int = 1000  # samples a shard of the pack
    # the share of the samples a pack may skip for a corrupt file (a truncated image, .pt or
    # pickle: named in the log and the pack's index.json); beyond it the pack stops and lists them
    max_corrupt: float = MAX_CORRUPT
    loader_workers: int = 1  # DataLoader processes a training process reads its batches with (0: itself)
    # a frozen pretrained image tower (model.encoder clip:/hf:, encoder_train_layers 0): its
    # patch tokens are packed once (image_tokens.npy) and training runs the fusion and heads
    # on them; false runs the tower on every batch (the same numbers, slower: to measure)
    image_feature_cache: bool = True
    # draw samples with probability ∝ frequency(named part)^-part_balance, so that rare parts
    # (a bottle's cap is named in ~1% of prompts) are seen more often; 0 draws uniformly
    part_balance: float = 0.3
    # this share of every batch is drawn from the synthetic source's pack of replay_samples
    # scenes of train_seed (what the default model trained on) while training on another
    # source: a fine-tune that keeps the kinds it knew (docs/real-data.md, "Fine-tuning")
    replay: float = 0.0
    replay_samples: int = 40_000
    # optimisation
    batch_size: int = 64
    lr: float = 1e-3
    min_lr: float = 2e-5
    weight_decay: float = 0.01
    warmup_steps: int = 300
    grad_clip: float = 1.0
    ema_decay: float = 0.999  # the weights that are evaluated and exported
    target_ema_decay: float = 0.95  # θ⁻, the consistency target (Song et al.'s μ for distillation)
    bf16: bool = True  # bfloat16 autocast for the condition encoder, where the CPU has AMX or AVX512-BF16 (else float32)
    # on a GPU: "bf16" (autocast, Ampere and later), "fp16" (autocast with a gradient
    # scaler, for older GPUs) or "float32"; the losses and the optimiser stay float32
    gpu_precision: str = "bf16"
    # budget: training stops at whichever comes first; the LR follows the cosine of progress
    max_minutes: float = 70.0
    max_steps: int = 0  # 0: no step limit
    # losses: L_score + L_consistency + L_detection (the paper's), plus the auxiliary heads
    grounding_weight: float = 1.0
    grounding_sigma: float = 0.09  # the grounding target's Gaussian, in [-1, 1] units
    presence_weight: float = 0.5
    detection_weighting: bool = True  # λ(t) = min(σ_data² / c_out(t)², cap) in L_detection (else 1)
    detection_weight_cap: float = 4.0
    # how L_consistency and L_detection pick the grasp x_0 they noise: "uniform" = any of the
    # target's grasps at random, independently of z (the paper's; the score network always
    # uses it); "coupled" = the grasp the noise z points to (model.losses.coupled_grasp):
    # better merged but not at one draw (docs/model.md); "selective" = coupled only where the
    # mean of the target's grasps is none of them (model.losses.mean_is_grasp), else uniform
    grasp_draw: str = "uniform"
    coupling_scale: float = 0.5  # the noise's reach in coupled_grasp, in the grasps' RMS spread
    # noise draws (and grasps) per sample in L_score, L_consistency, L_detection: the heads
    # cost little next to the encoder and fusion, so 8 draws learn faster per second (docs/model.md)
    draws_per_condition: int = 8
    # this share of L_consistency's and L_detection's draws of t_i from the intervals below
    # small_t_max (0: all uniform, the paper's); small t is the model's weakest (docs/model.md)
    small_t_fraction: float = 0.0
    small_t_max: float = 50.0
    # start from a trained model.pt instead of a random initialisation (a fine-tune): the
    # parameters it lacks (a module switched on since, such as ``model.refine``) keep theirs
    init_from: str = ""
    # bookkeeping
    seed: int = 0
    threads: int = 0  # 0: torch's default
    log_every: int = 50
    eval_every_minutes: float = 10.0
    checkpoint_every_minutes: float = 5.0
    snapshot_minutes: tuple[int, ...] = ()  # also keep tuned weights model-<m>min.pt at these minutes
    tune_steps: tuple[int, ...] = (3, 10)  # time points are tuned for every count up to the largest

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        d = dict(d)
        model, data = d.pop("model", {}), d.pop("data", {})  # weights from before data sources: synthetic
        for section, values, prefix in ((ModelConfig, model, "model."), (DataConfig, data, "data."), (cls, d, "")):
            _refuse_unknown(section, values, prefix)
        model, data = ModelConfig(**model), DataConfig.from_dict(data)
        if "tune_steps" in d:
            d["tune_steps"] = tuple(d["tune_steps"])
        return cls(model=model, data=data, **d).checked()

    def checked(self) -> "TrainConfig":
        self.data.checked()  # its refusals are ConfigErrors too
        if self.gpu_precision not in GPU_PRECISIONS:
            raise ConfigError(f"gpu_precision must be one of {', '.join(GPU_PRECISIONS)}, got {self.gpu_precision!r}")
        if not 0.0 <= self.replay < 1.0:
            raise ConfigError(f"replay is the share of a batch drawn from the synthetic scenes: in [0, 1), got {self.replay}")
        if self.replay and self.data.source == SYNTHETIC:
            raise ConfigError("replay draws synthetic scenes beside another data.source; the synthetic source needs none")
        if self.grasp_draw not in GRASP_DRAWS:
            raise ConfigError(f"grasp_draw must be one of {', '.join(GRASP_DRAWS)}, got {self.grasp_draw!r}")
        if not 0.0 <= self.max_corrupt <= 1.0:
            raise ConfigError(f"max_corrupt is the share of samples a pack may skip for a corrupt file: in [0, 1], "
                              f"got {self.max_corrupt}")
        return self


@dataclass
class RefitConfig:
    """Stage 2 (``python -m model.refit``): the heads of a trained model.pt trained further on
    the conditions y of its frozen encoder, computed once. Everything else (the schedule,
    draws per condition, λ(t), the EMA decays, the training set) is the checkpoint's own."""

    # --set names these keys (docs/model.md, "Stage 2", lists them with their meaning)
    checkpoint: str = "runs/default/model.pt"
    run_dir: str = "runs/default/refit"
    max_steps: int = 20_000  # the name stage 1 uses; `steps` is taken for it (ALIASES)
    batch_size: int = 256  # conditions a step, each with the checkpoint's draws_per_condition noise draws
    lr: float = 3e-4
    min_lr: float = 1e-5
    warmup_steps: int = 200
    grasp_draw: str = "selective"  # see TrainConfig.grasp_draw
    # a checkpoint that replayed synthetic scenes (a fine-tune, TrainConfig.replay) refits on
    # them too, in the same share of each batch: the conditions of at most this many of them
    replay_rows: int = 8000
    eval_every_steps: int = 5000
    checkpoint_every_minutes: float = 5.0
    log_every: int = 100
    seed: int = 0
    threads: int = 0  # 0: torch's default

    # Older spellings --set still takes: the refit's step count was `steps` until it took
    # stage 1's name, and REFIT_ARGS written then keep working.
    ALIASES = {"steps": "max_steps"}

    def checked(self) -> "RefitConfig":
        if self.grasp_draw not in GRASP_DRAWS:
            raise ConfigError(f"grasp_draw must be one of {', '.join(GRASP_DRAWS)}, got {self.grasp_draw!r}")
        return self


def _coerce(value: str, current: Any) -> Any:
    if isinstance(current, bool):
        if value.lower() in ("1", "true", "yes"):
            return True
        if value.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"expected a boolean, got {value!r}")
    if isinstance(current, tuple):
        return tuple(int(v) for v in value.split(",") if v)
    return type(current)(value) if current is not None else value


def _kind(current: Any) -> str:
    """What a key takes, for the message that refuses a value."""
    if isinstance(current, bool):
        return "true or false"
    if isinstance(current, tuple):
        return "integers separated by commas"
    return {int: "an integer", float: "a number"}.get(type(current), type(current).__name__)


def _refuse_unknown(cls, values: dict[str, Any], prefix: str) -> None:
    """A config file's (or a record's) keys that ``cls`` lacks, refused by name."""
    unknown = set(values) - {f.name for f in fields(cls)}
    if unknown:
        raise ConfigError(f"unknown config keys: {', '.join(prefix + k for k in sorted(unknown))} "
                          f"(the keys of {cls.__name__} are: {', '.join(prefix + f.name for f in fields(cls))})")


def apply_overrides(cfg: Any, overrides: list[str]) -> Any:
    """``key=value`` pairs; ``model.key=value`` reaches the network's config."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set needs key=value, got {item!r}")
        key, value = item.split("=", 1)
        target: Any = cfg
        *path, name = key.strip().split(".")
        for p in path:
            parent, target = target, getattr(target, p, None)
            if not is_dataclass(target):
                nested = [f.name for f in fields(parent) if is_dataclass(getattr(parent, f.name))]
                raise ConfigError(f"unknown config key {key!r}: {p!r} is no section of {type(parent).__name__}"
                                 f" (its sections: {', '.join(nested) or 'none'})")
        name = getattr(target, "ALIASES", {}).get(name, name)
        valid = [f.name for f in fields(target)]
        if name not in valid:
            prefix = ".".join(path) + "." if path else ""
            nested = [f"{prefix}{f.name}.*" for f in fields(target) if is_dataclass(getattr(target, f.name))]
            plain = [prefix + f.name for f in fields(target) if not is_dataclass(getattr(target, f.name))]
            raise ConfigError(f"unknown config key {key!r} of {type(target).__name__}; the keys are: "
                             + ", ".join(plain + nested))
        current = getattr(target, name)
        try:
            setattr(target, name, _coerce(value, current))
        except ValueError:  # int("abc"), float("fast"): the value given, not a bug
            raise ConfigError(f"--set {item}: {key} takes {_kind(current)}, got {value!r}") from None
    return cfg


def load_config(path: str | None, overrides: list[str]) -> TrainConfig:
    cfg = TrainConfig.from_dict(_read_config_file(path)) if path else TrainConfig()
    return apply_overrides(cfg, overrides).checked()


def _read_config_file(path: str) -> dict[str, Any]:
    """A ``--config`` file's fields (a missing file is a FileNotFoundError, which names it)."""
    try:
        d = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"--config {path}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    if not isinstance(d, dict):
        raise ConfigError(f"--config {path}: expected a JSON object of TrainConfig fields, got {type(d).__name__}")
    return d


