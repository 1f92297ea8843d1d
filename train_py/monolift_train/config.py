"""Configs: one TOML file in ``models/`` read into the dataclasses below.

Every architecture number lives in the config; nothing in ``model.py`` hard-codes a size.
Unknown keys, wrong types and inconsistent values raise :class:`ConfigError` naming the
file and the field.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

VARIANTS = ("trikd", "rgb-only", "rgbd")
SPATIAL_NORMS = ("none", "frame")
HEADS = ("gaussian", "discrete")
PRECISIONS = ("fp32", "bf16")


class ConfigError(ValueError):
    """A config file that cannot be used; the message names the file and the field."""


@dataclass
class DataConfig:
    # --- where the demonstrations are ---
    path: str = "data/quickstart.hdf5"
    """HDF5 file in the robomimic/LIBERO layout (relative paths: to the repo root)."""
    origin: str = "metaworld"
    """Where ``path`` comes from: ``metaworld`` (the data stage collects it with the scripted
    experts) or ``file`` (it exists already, e.g. from ``import-lerobot`` or
    ``import-libero``: the data stage only checks it and adds heatmaps)."""
    camera: str = "corner2"
    """Camera whose ``<camera>_rgb`` / ``<camera>_depth`` streams are used."""
    tasks: list[str] = field(default_factory=list)
    """Tasks to collect and train on; empty means every task in the file."""
    demos_per_task: int = 20
    """Successful expert demonstrations kept per task (paper: 20 for Meta-World)."""
    max_episode_steps: int = 500
    """Step limit of one episode, in collection and in evaluation."""
    depth_source: str = "sim"
    """``sim`` (simulator depth) or ``depth-anything-v2:<dir>`` (local weights)."""
    heatmap_range: list[float] = field(default_factory=list)
    """``[near, far]`` metres: heatmaps of metric depth on this fixed range (1/depth mapped
    linearly, clipped) instead of each frame's min-max; empty: per-frame min-max. Only with
    ``depth_source = "sim"`` (an estimator's relative depth has no metres); an
    ``rgbd-sensor`` artifact computes its heatmaps the same way."""
    seed: int | None = None
    """Seed of the demonstrations (and of the evaluation episodes, offset from it); unset:
    ``train.seed``. Studies fix it so training seeds vary on the same data."""
    heldout_path: str = ""
    """Held-out demonstrations for validation during training (empty: none): the data stage
    collects them from ``heldout_seed`` (task variations and attempts disjoint from the
    training and the evaluation episodes), and training writes their NLL and MSE per path to
    ``validation.csv`` at every checkpoint."""
    heldout_seed: int = 2000003
    heldout_demos: int = 8
    """Demonstrations per task in the held-out file."""
    synthetic: bool = False
    """Use the built-in synthetic generator instead of a simulator (CI, no MuJoCo)."""
    synthetic_episodes: int = 8
    """Synthetic generator: episodes per task."""
    synthetic_steps: int = 24
    """Synthetic generator: steps per episode."""

    def validate(self, where: str) -> None:
        _positive(where, "data.demos_per_task", self.demos_per_task)
        _positive(where, "data.max_episode_steps", self.max_episode_steps)
        _positive(where, "data.synthetic_episodes", self.synthetic_episodes)
        _positive(where, "data.heldout_demos", self.heldout_demos)
        if self.synthetic_steps < 2:
            raise ConfigError(f"{where}: data.synthetic_steps must be >= 2, got {self.synthetic_steps}")
        if self.origin not in ("metaworld", "file"):
            raise ConfigError(f"{where}: data.origin must be 'metaworld' or 'file', got {self.origin!r}")
        if not (self.depth_source == "sim" or self.depth_source.startswith("depth-anything-v2:")):
            raise ConfigError(
                f"{where}: data.depth_source must be 'sim' or 'depth-anything-v2:<dir>', got {self.depth_source!r}"
            )
        if self.heatmap_range:
            from .depth import check_range

            if len(self.heatmap_range) != 2:
                raise ConfigError(
                    f"{where}: data.heatmap_range must be [near, far] in metres, got {self.heatmap_range}"
                )
            try:
                check_range(self.heatmap_range)
            except ValueError as e:
                raise ConfigError(f"{where}: data.heatmap_range: {e}") from None
            if self.depth_source != "sim":
                raise ConfigError(
                    f"{where}: data.heatmap_range needs metric depth (depth_source = 'sim'); "
                    f"{self.depth_source!r} gives relative depth, which only a per-frame min-max can scale"
                )


@dataclass
class ModelConfig:
    # --- observation ---
    image_size: int = 128
    """Square frame side in pixels (frames are h = w = image_size, uint8 RGB)."""
    history: int = 4
    """H: frames in the observation window (the current frame and H-1 before it)."""
    action_dim: int = 4
    """A: action dimensions (Meta-World: xyz end-effector delta + gripper)."""
    lang_dim: int = 384
    """Instruction embedding size; 384 is MiniLM-L6's output and fixed by it."""

    # --- encoder: ResNet-18-style, trained from scratch ---
    stem_channels: int = 64
    """Channels of the 7x7/2 stem convolution (followed by a 3x3/2 max-pool)."""
    stage_channels: list[int] = field(default_factory=lambda: [64, 128, 256])
    """Channels per residual stage; stage i > 0 halves the resolution. ResNet-18 has
    [64, 128, 256, 512]; we drop the last stage (4.7M of its 11M parameters) so the
    decoder gets the budget and 128x128 frames still give an 8x8 token grid."""
    stage_blocks: list[int] = field(default_factory=lambda: [2, 2, 2])
    """BasicBlocks per stage (ResNet-18: 2 each)."""
    norm_groups: int = 8
    """GroupNorm groups in the encoder. GroupNorm, not BatchNorm: the encoder is shared
    between RGB and depth heatmaps, and BatchNorm's running statistics would average the
    two modalities and leave the RGB-only student with statistics it never sees."""

    # --- temporal decoder ---
    d_model: int = 256
    """Token width D of the spatial tokens, the decoder and the fusion attention."""
    decoder_layers: int = 5
    """L: decoder blocks (masked self-attention, cross-attention, feed-forward)."""
    decoder_heads: int = 8
    ff_dim: int = 1024
    """Hidden width of each decoder block's feed-forward layer."""
    dropout: float = 0.0
    """Dropout in the decoder. 0 keeps CPU training bitwise reproducible and resumable."""

    # --- teacher fusion (Dual-Path Cross-Modal Fusion, paper 4.2.1) ---
    fusion_heads: int = 8

    # --- policy head ---
    head_layers: int = 3
    """M: linear layers of the MLP head (the last one outputs mean and raw std)."""
    head_hidden: int = 256
    min_std: float = 1e-3
    """Floor on the predicted standard deviation: std = min_std + softplus(raw)."""
    head: str = "gaussian"
    """``gaussian`` (MonoLift's head: mean and std, Eq. 1) or ``discrete`` (RT-1 style:
    ``action_bins`` uniform bins per dimension over the action bounds, cross-entropy; it
    deploys the centre of the most likely bin as the mean, the categorical's spread as std)."""
    action_bins: int = 256

    def validate(self, where: str) -> None:
        for name in (
            "image_size",
            "history",
            "action_dim",
            "lang_dim",
            "stem_channels",
            "d_model",
            "decoder_layers",
            "decoder_heads",
            "ff_dim",
            "fusion_heads",
            "head_layers",
            "head_hidden",
            "norm_groups",
            "action_bins",
        ):
            _positive(where, f"model.{name}", getattr(self, name))
        if self.head not in HEADS:
            raise ConfigError(f"{where}: model.head must be one of {HEADS}, got {self.head!r}")
        if len(self.stage_channels) != len(self.stage_blocks) or not self.stage_channels:
            raise ConfigError(
                f"{where}: model.stage_channels ({self.stage_channels}) and model.stage_blocks "
                f"({self.stage_blocks}) must be non-empty and of equal length"
            )
        if self.image_size % self.stride != 0:
            raise ConfigError(
                f"{where}: model.image_size {self.image_size} must be divisible by the encoder stride {self.stride}"
            )
        for heads_name in ("decoder_heads", "fusion_heads"):
            heads = getattr(self, heads_name)
            if self.d_model % heads:
                raise ConfigError(
                    f"{where}: model.d_model {self.d_model} is not divisible by model.{heads_name} {heads}"
                )
        for c in [self.stem_channels, *self.stage_channels]:
            if c % self.norm_groups:
                raise ConfigError(
                    f"{where}: encoder channels {c} not divisible by model.norm_groups {self.norm_groups}"
                )
        if self.head_layers < 1:
            raise ConfigError(f"{where}: model.head_layers must be >= 1")
        if not (0.0 <= self.dropout < 1.0):
            raise ConfigError(f"{where}: model.dropout must be in [0, 1), got {self.dropout}")
        if self.min_std <= 0:
            raise ConfigError(f"{where}: model.min_std must be > 0, got {self.min_std}")

    @property
    def stride(self) -> int:
        """Total downsampling of the encoder: stem conv /2, max-pool /2, each later stage /2."""
        return 4 * 2 ** (len(self.stage_channels) - 1)

    @property
    def tokens_per_frame(self) -> int:
        """N: spatial tokens per frame (the encoder's output grid)."""
        side = self.image_size // self.stride
        return side * side


@dataclass
class LossConfig:
    variant: str = "trikd"
    """``trikd`` (teacher + student, distillation), ``rgb-only`` (student alone, no teacher,
    no distillation: the paper's "w/o TriKD"), ``rgbd`` (teacher alone: depth also needed at
    inference, the paper's RGB+Depth baseline)."""
    spatial: bool = True
    """Use L_SD (Eq. 2). Only meaningful for ``trikd``."""
    temporal: bool = True
    """Use L_TD (Eq. 3). Needs H >= 3."""
    action: bool = True
    """Use L_AD (Eq. 4)."""
    lambda_spatial: float = 1.0
    spatial_norm: str = "none"
    """L_SD on raw tokens (``none``, Eq. 2 as written) or on tokens standardised across the
    frames of the batch (``frame``: scale-free, cannot be met by an encoder that ignores its
    images; see ``losses.spatial_distillation``)."""
    lambda_temporal: float = 1.0
    lambda_action: float = 0.1
    distill_start: int = 0
    """Training steps with no distillation at all (λs, λt, λa multiplied by 0): the teacher
    and the student first learn from the expert alone. From a random teacher the three terms
    pull the student towards image-independent features (README, "Reduced protocol")."""
    distill_ramp: int = 0
    """After ``distill_start``, the distillation weights rise linearly from 0 to their
    values over this many steps (0: at once)."""
    detach_teacher: bool = True
    """Teacher-side quantities enter L_SD / L_TD / L_AD as constants (no gradient). The
    teacher then learns only from the expert (its own Eq. 1 term) and the distillation
    terms only move the student; without the detach, L_SD would also pull the shared
    encoder's depth features toward the RGB ones and the two paths could collapse."""
    teacher_checkpoint: str = ""
    """A finished ``rgbd`` run's checkpoint (relative to the repository unless absolute): the
    teacher trained first, then frozen. Only with ``variant = "trikd"``. The run then trains
    the student alone (encoder, decoder and head, drawn as ``rgb-only`` draws them for the
    same seed) on its Eq. 1 term and L_SD / L_TD / L_AD towards the frozen teacher's outputs
    on the same windows (eval mode, no gradient); the teacher's own data, model and heatmap
    settings must equal this run's. ``""``: the paper's joint training. Issue 16's
    exploratory arm, not its pre-registered protocol."""

    def validate(self, where: str, model: ModelConfig) -> None:
        if self.variant not in VARIANTS:
            raise ConfigError(f"{where}: loss.variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.spatial_norm not in SPATIAL_NORMS:
            raise ConfigError(f"{where}: loss.spatial_norm must be one of {SPATIAL_NORMS}, got {self.spatial_norm!r}")
        for name in ("lambda_spatial", "lambda_temporal", "lambda_action", "distill_start", "distill_ramp"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{where}: loss.{name} must be >= 0")
        if self.teacher_checkpoint and self.variant != "trikd":
            raise ConfigError(
                f"{where}: loss.teacher_checkpoint (a frozen teacher to distil from) needs "
                f'loss.variant = "trikd", got {self.variant!r}'
            )
        if self.uses_action and model.head != "gaussian":
            raise ConfigError(
                f"{where}: loss.action (Eq. 4, a KL between Gaussians) needs model.head = "
                f'"gaussian", got {model.head!r}; set loss.action = false'
            )
        if self.uses_temporal and model.history < 3:
            raise ConfigError(
                f"{where}: loss.temporal needs model.history >= 3 (central differences over the "
                f"central H-2 steps), got history = {model.history}; set loss.temporal = false "
                f"or raise model.history"
            )

    def distill_scale(self, step: int | None) -> float:
        """The factor on the three distillation weights at training step ``step`` (0-based;
        None: fully on, as after training)."""
        if step is None or step >= self.distill_start + self.distill_ramp:
            return 1.0
        if step < self.distill_start:
            return 0.0
        return (step - self.distill_start + 1) / (self.distill_ramp + 1)

    @property
    def has_student(self) -> bool:
        return self.variant in ("trikd", "rgb-only")

    @property
    def has_teacher(self) -> bool:
        """The model trains (and exports) a teacher path of its own; a frozen teacher
        (``teacher_checkpoint``) lives outside it."""
        return self.variant == "rgbd" or (self.variant == "trikd" and not self.teacher_checkpoint)

    @property
    def frozen_teacher(self) -> bool:
        return bool(self.teacher_checkpoint)

    @property
    def needs_heatmaps(self) -> bool:
        """Training reads the heatmaps: for its own teacher path or for the frozen teacher."""
        return self.has_teacher or self.frozen_teacher

    @property
    def uses_spatial(self) -> bool:
        return self.variant == "trikd" and self.spatial

    @property
    def uses_temporal(self) -> bool:
        return self.variant == "trikd" and self.temporal

    @property
    def uses_action(self) -> bool:
        return self.variant == "trikd" and self.action


@dataclass
class TrainConfig:
    steps: int = 20000
    batch_size: int = 64
    """Samples per optimiser step on each process (per rank under torchrun)."""
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 500
    """Linear warm-up, then cosine decay to lr * min_lr_ratio at ``steps``."""
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    seed: int = 0
    augment_shift: int = 4
    """Random-shift augmentation (pad by this many pixels, crop back), the same shift for
    RGB and heatmap of a sample; 0 disables."""
    log_every: int = 10
    checkpoint_every: int = 500
    out_dir: str = "runs/default"
    """Checkpoints (``last.pt``), ``metrics.csv`` and the config copy go here."""
    device: str = "auto"
    """``auto`` (CUDA when present), ``cpu`` or ``cuda``."""

    # --- speed: each option keeps the maths; only rounding differs (benches/train_throughput.py) ---
    precision: str = "bf16"
    """``fp32`` or ``bf16``: autocast to bfloat16 (AMX / AVX-512-BF16 convolutions and
    products); master weights, the optimiser and the loss stay fp32. On a device without
    bf16 support the run warns once and trains in fp32 (``precision_strict`` refuses)."""
    precision_strict: bool = False
    """Refuse to start instead of falling back to fp32 when bf16 is not supported."""
    fused_stem: bool = True
    """Train the encoder stem's GroupNorm + ReLU + max-pool as one op (``fused.py``): the
    same values and gradients to float rounding, ~1.5x less time on the largest feature
    map. Export and inference use the plain modules either way."""
    fused_norm: bool = True
    """Train the encoder stages' GroupNorms with their ReLU and residual add, and with
    ``fused_stem`` the stem's op, as C++ kernels (``norm_kernel.py``, built on first use in
    ~1 min, then cached; without a compiler: one warning line, then the plain modules and
    ``fused.py``'s stem): the same values and gradients to float rounding. They keep the
    maps' layout, so the encoder runs channels-last (the frames arrive so) with or without
    ``channels_last``. CPU only; export and inference use the plain modules either way."""
    channels_last: bool = False
    """Encoder weights and activations in channels-last memory format. Off: measured level
    with the default layout here (the float frames come out of the uint8 HWC permute
    channels-last-strided already, and torch's channels-last GroupNorm is slow)."""
    one_encoder_call: bool = False
    """TriKD: the student's RGB frames and the teacher's heatmaps through the shared encoder
    in one call of 2x the frames, instead of two calls."""
    compile: bool = False
    """``torch.compile`` the fusion, decoder, head and loss (inductor): ~1.1x more at 96x96
    here, after ~30 s of compiling at the start of every process (off: the quickstart and
    the tests train for minutes). A compile failure warns and trains eagerly. The simulator
    must not share the process (Mesa's LLVM and inductor's clash); training never renders."""
    threads: int = 0
    """Intra-op threads (``torch.set_num_threads``); 0 keeps torch's default (the cores)."""
    interop_threads: int = 0
    """Inter-op threads; 0 keeps torch's default."""
    grad_norms: bool = True
    """Every ``log_every`` steps, log in ``metrics.csv`` the gradient norm that each weighted
    loss term sends to the shared encoder and decoder (``gn_encoder_spatial``, ...): one
    extra backward per term on those steps (~5% of a TriKD run at log_every 50). A
    logging step runs eagerly under ``train.compile``; not logged under torchrun."""

    def validate(self, where: str) -> None:
        if self.precision not in PRECISIONS:
            raise ConfigError(f"{where}: train.precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.threads < 0 or self.interop_threads < 0:
            raise ConfigError(f"{where}: train.threads and train.interop_threads must be >= 0")
        for name in ("steps", "batch_size", "log_every", "checkpoint_every"):
            _positive(where, f"train.{name}", getattr(self, name))
        if self.lr <= 0:
            raise ConfigError(f"{where}: train.lr must be > 0")
        if self.warmup_steps < 0 or self.augment_shift < 0:
            raise ConfigError(f"{where}: train.warmup_steps and train.augment_shift must be >= 0")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"{where}: train.device must be auto, cpu or cuda, got {self.device!r}")


@dataclass
class ControlConfig:
    rate_hz: float = 20.0
    """Control rate of the deployed policy (Meta-World and the paper's real robot: 20 Hz)."""

    def validate(self, where: str) -> None:
        if self.rate_hz <= 0:
            raise ConfigError(f"{where}: control.rate_hz must be > 0")


@dataclass
class Config:
    name: str = "default"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    source: str = field(default="<defaults>", compare=False)
    """The file this config was read from (not a TOML key)."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        where = self.source
        self.data.validate(where)
        self.model.validate(where)
        self.loss.validate(where, self.model)
        self.train.validate(where)
        self.control.validate(where)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("source")
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def sha256(self) -> str:
        return hashlib.sha256(self.to_json().encode()).hexdigest()

    @property
    def data_seed(self) -> int:
        """The demonstrations' seed: ``data.seed``, else ``train.seed``."""
        return self.train.seed if self.data.seed is None else self.data.seed

    def replace(self, **sections) -> "Config":
        """A copy with some fields changed: ``cfg.replace(loss={"variant": "rgb-only"})``."""
        d = self.to_dict()
        for sec, values in sections.items():
            if isinstance(values, dict):
                d[sec].update(values)
            else:
                d[sec] = values
        return from_dict(d, self.source)


def changed_keys(a: dict, b: dict, prefix: str = "") -> list[tuple[str, object, object]]:
    """(dotted key, value in a, value in b) for every key whose value differs between two
    ``Config.to_dict()`` results."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += changed_keys(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append((f"{prefix}{k}", va, vb))
    return out


def _positive(where: str, name: str, value) -> None:
    if not isinstance(value, (int, float)) or value <= 0:
        raise ConfigError(f"{where}: {name} must be a positive number, got {value!r}")


def _check_type(where: str, key: str, value, hint) -> None:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType) and type(None) in typing.get_args(hint):
        if value is None:
            return
        (hint,) = [a for a in typing.get_args(hint) if a is not type(None)]
        origin = typing.get_origin(hint)
    if origin is list:
        (item,) = typing.get_args(hint)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: {key} must be a list, got {type(value).__name__}")
        for i, v in enumerate(value):
            _check_type(where, f"{key}[{i}]", v, item)
        return
    ok = {
        int: lambda v: isinstance(v, int) and not isinstance(v, bool),
        float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
        bool: lambda v: isinstance(v, bool),
        str: lambda v: isinstance(v, str),
    }[hint](value)
    if not ok:
        raise ConfigError(f"{where}: {key} must be {hint.__name__}, got {value!r}")


def _build(cls, values: dict, where: str, prefix: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.name != "source"}
    kwargs = {}
    for key, value in values.items():
        full = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(
                f"{where}: unknown key '{full}' (known in [{prefix.rstrip('.') or 'top level'}]: "
                f"{', '.join(sorted(names))})"
            )
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: '{full}' must be a [{full}] table")
            kwargs[key] = _build(hint, value, where, f"{full}.")
        else:
            _check_type(where, full, value, hint)
            kwargs[key] = float(value) if hint is float else value
    if cls is Config:
        kwargs["source"] = where
    return cls(**kwargs)


def from_dict(d: dict, where: str = "<dict>") -> Config:
    return _build(Config, d, where, "")


def override(cfg: Config, assignments: list[str]) -> Config:
    """``cfg`` with ``SECTION.KEY=VALUE`` assignments applied (VALUE parsed as TOML; a bare
    word is a string). Checked like a config file: unknown fields and bad values fail."""
    changes: dict[str, dict] = {}
    for a in assignments:
        key, sep, value = a.partition("=")
        section, dot, field = key.strip().partition(".")
        if not sep or not dot or not field:
            raise ConfigError(f"--set {a!r}: expected SECTION.KEY=VALUE, e.g. loss.variant=rgb-only")
        try:
            v = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            v = value
        if section not in cfg.to_dict():
            raise ConfigError(f"--set {a!r}: no config section {section!r}")
        changes.setdefault(section, {})[field] = v
    if not changes:
        return cfg
    return cfg.replace(**changes)


def load(path: str | Path) -> Config:
    """Read a TOML config; every problem is a :class:`ConfigError` naming ``path``."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return from_dict(raw, str(path))
