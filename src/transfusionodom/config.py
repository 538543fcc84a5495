"""Configuration: YAML -> typed, validated dataclasses (OmegaConf structured configs).

One :class:`Config` holds every section. ``load_config(path, overrides)`` merges
the defaults below, a YAML file (which may name a ``base:`` YAML to start from)
and ``key=value`` overrides, refuses unknown keys and wrong types with a
:class:`UserError`, and returns the typed object. ``save_config`` writes the
resolved config that every run directory carries.

Sections, in the order data flows: ``data`` (which sequences), ``preprocess``
(paper Sec. III.A), ``model`` (III.B-D), ``loss`` (III.E), ``optim`` and
``trainer`` (IV.A), ``calibration`` (the post-hoc sigma calibration, not in the paper).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from transfusionodom.config_checks import check_values
from transfusionodom.errors import UserError, first_line
from transfusionodom.fsutil import write_text
from transfusionodom.precision import TRAINING_PRECISIONS

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


@dataclass
class DataConfig:
    source: str = "kitti"              # kitti | gazebo (simulator output uses the kitti layout)
    root: str = "data/kitti"           # dataset root (KITTI odometry layout)
    cache: str = ""                    # pre-processed cache folder; "" -> <root>/cache/<key>
    imu_source: str = "oxts"           # oxts (raw OXTS under root/raw) | mat (pre-aligned .mat) | none
    imu_root: str = ""                 # where oxts drives or NN.mat files live; "" -> <root>/raw or <root>/imu
    train_seqs: list[str] = field(default_factory=lambda: ["00", "01", "02", "04", "05", "06", "07", "08"])
    val_seqs: list[str] = field(default_factory=lambda: ["09", "10"])
    window: int = 8                    # W consecutive pairs per sample (paper: 8)
    stride: int = 4                    # windows start every `stride` pairs in training
    modalities: list[str] = field(default_factory=lambda: ["vertex", "normal", "imu"])
    # training augmentation: also every window played backwards in time (not in the paper;
    # see data/windows.py); doubles the training windows
    augment_reverse: bool = False
    augment_mirror: bool = False       # training windows also mirrored left-right (y -> -y); see data.md
    # training only: probability that a pair's IMU image is replaced by zeros (the normalised
    # training mean), so the LiDAR branch must carry the motion of that pair (not in the paper)
    imu_dropout: float = 0.0
    num_workers: int = 0


@dataclass
class PreprocessConfig:
    # spherical projection (eq. 1); paper's implementation table: 60 x 720
    height: int = 64
    width: int = 720
    fov_up: float = 3.0                # degrees
    fov_down: float = -25.0            # degrees
    min_range: float = 1.0             # metres
    max_range: float = 120.0
    # IMU image (eq. 3)
    imu_gamma: int = 10                # IMU samples per scan pair after resampling
    savgol_window: int = 11            # Savitzky-Golay window: samples of a 100 Hz stream (0.11 s at any rate)
    savgol_order: int = 3
    imu_height: int = 0                # 0 -> the LiDAR image height
    imu_width: int = 0                 # 0 -> the LiDAR image width
    imu_channels: int = 1              # 1 (grey image) or 3 (the row repeated)
    # camera images for the generalisation experiments
    image_height: int = 0              # 0 -> LiDAR height
    image_width: int = 0


@dataclass
class ModelConfig:
    name: str = "transfusionodom"
    lidar_layers: list[int] = field(default_factory=lambda: [3, 4, 6, 3])   # ResNet34
    imu_layers: list[int] = field(default_factory=lambda: [2, 2, 2, 2])     # ResNet18
    widths: list[int] = field(default_factory=lambda: [64, 128, 256, 512])
    stem_width: int = 64
    share_lidar_backbone: bool = True  # vertex and normal branches share weights (Sec. IV.C)
    # fusion: homogeneous (within a group) and heterogeneous (between groups)
    homogeneous_fusion: str = "smaf"   # smaf | concat | transformer
    heterogeneous_fusion: str = "transformer"  # transformer | concat | smaf
    transformer_mode: str = "two_stage"  # for homogeneous=transformer: two_stage | joint (three token sets)
    multi_layer: bool = True           # fuse after every layer (False: after layer 4 only)
    multi_task: bool = True            # four decoders incl. log-variances (False: pose only)
    token_grids: list[list[int]] = field(default_factory=lambda: [[15, 18], [12, 15], [10, 12], [6, 10]])
    fixed_token_grid: bool = False     # case (7): every layer uses the layer-4 grid
    clamp_token_grid: bool = False     # False: pool to the grid even where it is larger than the map (paper)
    # how a LiDAR pair enters the stem: "stack" = [frame_i; frame_i+1] (paper), "difference" =
    # [frame_i; frame_i+1 - frame_i] (the same numbers recoded; not in the paper)
    pair_input: str = "stack"
    # "point_to_plane": the pose head adds the motion of a few projective point-to-plane ICP
    # iterations on the LiDAR pair to its output and reads it (model/priors/icp.py; not in the paper)
    lidar_prior: str = "none"
    # "gyro": the pose head also adds the pair's rotation integrated from the gyroscope, read off the
    # IMU input (model/priors/gyro.py; not in the paper)
    imu_prior: str = "none"
    # with both priors: "gain" = each prior column times a gain fitted on the training motion;
    # "inverse_variance" = per pair, the ICP's and the gyro's rotation weighted by their own variances
    # (the ICP's Gauss-Newton variance; the gyro's from its disagreement with the ICP on the recording
    # at hand): model/priors/weighting.py (not in the paper)
    prior_fusion: str = "gain"
    # how the IMU window (gamma, 6) becomes the IMU image (H_IMU, W_IMU): "interpolate" = fixed
    # bilinear resize in the data loader (the paper's choice, Sec. III.A.2); "learned" = the loader
    # passes the raw window and the network enlarges it (backbone.LearnedImuEnlarge)
    imu_enlarge: str = "interpolate"
    heads: int = 4
    depth: int = 8                     # Transformer encoder layers per stage (TransFuser's 8)
    mlp_ratio: float = 4.0
    dropout: float = 0.1
    head_width: int = 1024             # [SMAF_l4; IMU_l4] pooled to this width
    rotation_dim: int = 3              # 3, or 4 for quaternions (set from loss.f2f_rotation)


@dataclass
class LossConfig:
    f2f_rotation: str = "euler"        # euler | axis_angle | quaternion | se3
    f2g_rotation: str = "se3"
    distance: str = "l2"               # l1 | l2
    weighting: str = "uncertainty"     # uncertainty (eq. 19-21) | fixed (eq. 15) | learned_scalar (eq. 16)
    beta: float = 100.0                # eq. 15 weight of rotation
    f2g_weight: float = 1.0
    log_var_min: float = -12.0         # soft bounds on s = log sigma^2
    log_var_max: float = 8.0
    # beta-NLL (Seitzer et al., ICLR 2022), not in the paper: each axis' term of eq. 19-21 is
    # weighted by stopgrad(sigma^2 / scale^2)^beta (scale: the head's output standardisation).
    # 0 = eq. 19-21 as written; 1 = the mean is fitted as by a standardised L2 loss.
    nll_beta: float = 0.0
    # not in the paper: separate log-variances for the f2f and the f2g terms (a second
    # pair of log-variance decoders used only for f2g), so the predicted f2f sigma is trained for
    # the f2f error alone. false = eq. 19-21 as written (one s per axis for both).
    separate_f2g_log_var: bool = False


@dataclass
class OptimConfig:
    optimizer: str = "adamw"
    lr: float = 1e-4                   # the paper is silent; AdamW 1e-4 (TransFuser / MLF-VO practice)
    weight_decay: float = 1e-2
    scheduler: str = "cosine"          # cosine | none
    warmup_steps: int = 0
    batch_size: int = 16               # windows per batch (paper: 16)
    grad_clip: float = 1.0
    ema_decay: float = 0.0             # > 0: validate, checkpoint and predict with an EMA of the weights


@dataclass
class TrainerConfig:
    """Passed to lightning.Trainer (only the keys set here)."""
    accelerator: str = "auto"
    devices: Any = "auto"
    num_nodes: int = 1
    strategy: str = "auto"
    precision: str = "auto"           # auto: chosen by the hardware (transfusionodom.precision)
    max_epochs: int = 250
    max_steps: int = -1
    max_time: Optional[str] = None     # "DD:HH:MM:SS"
    log_every_n_steps: int = 10
    check_val_every_n_epoch: int = 1
    val_check_interval: Optional[int] = None  # validate every N optimiser steps (across epochs) instead
    checkpoint_every_n_steps: int = 200
    deterministic: bool = False
    # train the network with channels-last activations and weights: the same numbers to float rounding,
    # a 14 % shorter demo step on a 2-core AVX2 CPU (docs/notes/2026-12-22-correction-gate-and-streaming.md)
    channels_last: bool = True
    # each pair's ICP prior computed once per run and reused at every later epoch (no gradient, the same
    # numbers; not with data.augment_reverse / augment_mirror): training.icp_memo
    reuse_icp: bool = True


@dataclass
class CalibrationConfig:
    """The post-hoc sigma calibration fitted at the end of training (not in the paper;
    :mod:`transfusionodom.uncertainty.calibration`)."""
    method: str = "isotonic"           # isotonic (monotone map raw -> calibrated sigma) | variance_scale
    fit_on: str = "val"                # val (the validation pairs) | train+val (also every training pair)
    # train+val (and the ICP's offsets, the turn term): 0 = every training sequence; N = N of them, evenly
    # spread over data.train_seqs (each calibrated checkpoint predicts these pairs once more)
    train_worlds: int = 0
    bins: int = 8                      # isotonic: equal-count bins of the raw sigma per axis (knots)
    # isotonic: a bin's sigma from its q-quantile of |error| (q = 0.9545: half of it), not its RMS, so a few
    # pairs far out do not widen the bin; 0 = the RMS. Needs bins of some hundred pairs (fit_on=train+val)
    bin_quantile: float = 0.0
    # the checkpoints the end of training calibrates (each predicts its calibration pairs once more)
    checkpoints: list = field(default_factory=lambda: ["best", "last"])
    # models with both priors: rotation axes whose gyro bias is estimated from the ICP along each
    # sequence and removed (transfusionodom.uncertainty.bias); [] turns it off
    bias_axes: list = field(default_factory=lambda: ["roll", "pitch", "yaw"])
    # models with the LiDAR prior: the map reads a + b log sigma + c log sigma_icp (the ICP's Gauss-Newton
    # sigma of the pair, large where the scene leaves an axis unconstrained) instead of the raw sigma
    icp_feature: bool = True
    # the turn term (transfusionodom.uncertainty.turn_rate): on these axes the calibrated variance also grows as
    # (kappa psi)^2 with the pair's predicted yaw psi, kappa fitted on the training sequences that turn
    # most, turn_pairs pairs of them (predicted once more per calibrated checkpoint); [] or 0 turns it off
    turn_axes: list = field(default_factory=lambda: ["roll", "pitch", "yaw"])
    turn_pairs: int = 800
    # models with a prior: before the sigmas, fit per axis the fraction of the decoders' correction kept,
    # on the validation pairs (transfusionodom.inference.gate); false keeps all of it
    correction_gate: bool = True


@dataclass
class Config:
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)


def resolve_config_path(path: str | Path) -> Path:
    """A path as given, else relative to the packaged configs/ (``paper.yaml``, ``ablation/case6.yaml``)."""
    p = Path(path)
    if p.is_file():
        return p
    for cand in (CONFIG_DIR / p, CONFIG_DIR / p.name, CONFIG_DIR / Path(*p.parts[1:]) if p.parts and p.parts[0] == "configs" else None):
        if cand is not None and cand.is_file():
            return cand
    raise UserError("config file not found", path)


def _load_yaml_chain(path: Path, seen: tuple[Path, ...] = ()):
    from omegaconf import DictConfig, OmegaConf

    if path in seen:
        raise UserError("config 'base:' chain loops back to itself", path)
    try:
        node = OmegaConf.load(path)
    except Exception as exc:  # yaml errors
        raise UserError(f"not valid YAML ({first_line(exc)})", path) from None
    if not isinstance(node, DictConfig):
        raise UserError(f"a config is a mapping of sections, not a {type(node).__name__}", path)
    base = node.pop("base", None)
    if base is None:
        return [node]
    if not isinstance(base, str) or not base:
        raise UserError(f"'base: {base}' is not the name of a YAML file", path)
    base_path = (path.parent / base) if (path.parent / base).is_file() else resolve_config_path(base)
    return _load_yaml_chain(base_path, seen + (path,)) + [node]


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Defaults <- YAML (with its ``base:`` chain) <- ``key=value`` overrides -> :class:`Config`."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    schema = OmegaConf.structured(Config)
    layers = _load_yaml_chain(resolve_config_path(path)) if path is not None else []
    where = str(path) if path is not None else "defaults"
    try:
        merged = OmegaConf.merge(schema, *layers)
    except (OmegaConfBaseException, TypeError, ValueError) as exc:  # merge raises TypeError for {} vs a list
        raise UserError(f"invalid config: {first_line(exc)}", where) from None
    for ov in overrides:
        if "=" not in ov:
            raise UserError(f"override {ov!r} is not key=value", where)
        try:
            merged = OmegaConf.merge(merged, OmegaConf.from_dotlist([ov]))
        except Exception as exc:  # OmegaConf's own errors, and YAML errors from parsing the value
            raise UserError(f"override {ov!r}: {first_line(exc)}", where) from None
    try:
        cfg: Config = OmegaConf.to_object(merged)  # type: ignore[assignment]
    except (OmegaConfBaseException, TypeError, ValueError) as exc:  # e.g. an interpolation that does not resolve
        raise UserError(f"invalid config: {first_line(exc)}", where) from None
    validate(cfg, where)
    return cfg


_CHOICES = {
    ("loss", "f2f_rotation"): ("euler", "axis_angle", "quaternion", "se3"),
    ("loss", "f2g_rotation"): ("euler", "axis_angle", "quaternion", "se3"),
    ("loss", "distance"): ("l1", "l2"),
    ("loss", "weighting"): ("uncertainty", "fixed", "learned_scalar"),
    ("model", "homogeneous_fusion"): ("smaf", "concat", "transformer"),
    ("model", "heterogeneous_fusion"): ("transformer", "concat", "smaf"),
    ("model", "transformer_mode"): ("two_stage", "joint"),
    ("model", "pair_input"): ("stack", "difference"),
    ("model", "imu_enlarge"): ("interpolate", "learned"),
    ("model", "lidar_prior"): ("none", "point_to_plane"),
    ("model", "imu_prior"): ("none", "gyro"),
    ("model", "prior_fusion"): ("gain", "inverse_variance"),
    ("data", "source"): ("kitti", "gazebo"),
    ("data", "imu_source"): ("oxts", "mat", "none"),
    ("trainer", "precision"): TRAINING_PRECISIONS,
    ("calibration", "method"): ("isotonic", "variance_scale"),
    ("calibration", "fit_on"): ("val", "train+val"),
}
MODALITIES = ("vertex", "normal", "imu", "rgb", "depth")


def normalize_seq(name: object) -> str:
    """Sequence names are strings; YAML reads ``[00, 01]`` as integers, so pad digits to two."""
    s = str(name)
    return s.zfill(2) if s.isdigit() else s


def validate(cfg: Config, where: str = "config") -> None:
    cfg.data.train_seqs = [normalize_seq(s) for s in cfg.data.train_seqs]
    cfg.data.val_seqs = [normalize_seq(s) for s in cfg.data.val_seqs]
    for (sec, key), choices in _CHOICES.items():
        val = getattr(getattr(cfg, sec), key)
        if val not in choices:
            raise UserError(f"{sec}.{key}={val!r} is not one of {', '.join(choices)}", where)
    bad = [m for m in cfg.data.modalities if m not in MODALITIES]
    if bad or not cfg.data.modalities:
        raise UserError(f"data.modalities {cfg.data.modalities} must be a non-empty subset of {MODALITIES}", where)
    if cfg.calibration.bins < 1:
        raise UserError(f"calibration.bins={cfg.calibration.bins} must be >= 1", where)
    axes = list(cfg.calibration.bias_axes)
    if any(a not in ("roll", "pitch", "yaw") for a in axes) or len(set(axes)) != len(axes):
        raise UserError(f"calibration.bias_axes={axes} must be distinct names among roll, pitch, yaw", where)
    names = [str(n) for n in cfg.calibration.checkpoints]
    if any(n not in ("best", "last") for n in names) or len(set(names)) != len(names):
        raise UserError(f"calibration.checkpoints={names} must be distinct names among best, last", where)
    cfg.calibration.checkpoints = names
    axes = list(cfg.calibration.turn_axes)
    if any(a not in ("x", "y", "z", "roll", "pitch", "yaw") for a in axes) or len(set(axes)) != len(axes):
        raise UserError(f"calibration.turn_axes={axes} must be distinct names among x, y, z, roll, pitch, yaw", where)
    if len(cfg.model.token_grids) != 4 or any(len(g) != 2 for g in cfg.model.token_grids):
        raise UserError("model.token_grids must be four [h, w] pairs", where)
    if cfg.model.widths and len(cfg.model.widths) != 4:
        raise UserError("model.widths must have four entries", where)
    check_values(cfg, where)
    # the rotation head follows the f2f representation: 4 numbers for quaternions
    cfg.model.rotation_dim = 4 if cfg.loss.f2f_rotation == "quaternion" else 3


def to_dict(cfg: Config) -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)  # type: ignore[return-value]


def from_dict(d: dict, where: str = "config") -> Config:
    """A :class:`Config` from a dict (a checkpoint's or a model file's config), checked like a file:
    an unknown key, a wrong type or a value out of range is a :class:`UserError` naming ``where``."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    if not isinstance(d, dict):
        raise UserError(f"the stored config is a {type(d).__name__}, not a mapping", where)
    try:
        cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(Config), d))
    except (OmegaConfBaseException, TypeError, ValueError) as exc:
        raise UserError(f"invalid stored config: {first_line(exc)}", where) from None
    validate(cfg, where)  # type: ignore[arg-type]
    return cfg  # type: ignore[return-value]


def save_config(cfg: Config, path: str | Path) -> Path:
    import yaml

    return write_text(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))
