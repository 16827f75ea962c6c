"""Typed configuration of the hybrid model, its losses, training and evaluation.

Four presets (:data:`PRESETS`):

* ``paper`` -- the numbers of FreeCloth's released code (10.83 M parameters without codes when
  ``generator.condition_on_garment`` is off; see ``drape info --preset paper``);
* ``cpu``   -- sized for a 2-core CPU: trains one variant in about 15 minutes, bundle < 30 MB;
* ``realtime`` -- ``cpu`` cut down to serve 30 frames a second on 2 CPU cores (0.69 M parameters,
  trained at 16,384 generated points a sample); the default bundle is this preset with its patch
  decoders distilled to 64/32/32 (``drape distill``, 0.59 M; docs/TRAINING.md);
* ``smoke`` -- tiny, a few steps, for tests (works on the toy template of ``models/toy.py``).

A :class:`Config` round-trips through a plain dict (:func:`to_dict` / :func:`from_dict`), which is
what checkpoints carry.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from drape.bundle_format import MODEL_VARIANTS as VARIANTS

Variant = Literal["hybrid", "deform-only", "no-cutmap"]


@dataclass
class PoseEncoderConfig:
    """Ed: PointNet++ over the template vertices, grouped in canonical space."""

    sa_points: tuple[int, ...] = (2048, 512, 128, 32)
    """centroids per set-abstraction level (farthest point samples of the previous level)"""
    sa_radii: tuple[float, ...] = (0.1, 0.2, 0.4, 0.8)
    """ball-query radius per level, metres"""
    sa_nsample: int = 32
    """neighbours per centroid"""
    sa_mlps: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128), (128, 128, 256), (256, 256, 512))
    """output widths of the shared MLP of each level (input: previous features + 3 relative xyz)"""
    fp_mlps: tuple[tuple[int, ...], ...] = ((256, 256), (256, 256), (256, 128), (128, 128, 128))
    """feature-propagation MLPs, coarse to fine; the last width is the per-vertex pose code size"""

    @property
    def code_dim(self) -> int:
        return self.fp_mlps[-1][-1]


@dataclass
class DecoderConfig:
    """POP's shape decoder (per body point)."""

    width: int = 256
    """hidden width; 5 shared layers (skip into layer 5), then 3-layer offset and normal heads"""
    trunk_layers: int = 4
    """shared layers before the skip layer (POP: 4)"""
    head_layers: int = 2
    """hidden layers of each head before its output layer (POP: 2)"""
    activation: Literal["softplus", "relu"] = "softplus"
    """POP's softplus; ``relu`` fuses into the matrix products on every runtime (softplus is an
    exp + log per value: most of the decoder's time on a CPU, docs/PERFORMANCE.md)"""


@dataclass
class CodeConfig:
    """Learnable garment codes, one set per garment."""

    global_dim: int = 64
    local_dim: int = 64
    """per template vertex, interpolated to body points"""
    init_std: float = 0.01


@dataclass
class PartEncoderConfig:
    """Eg: global PointNet over the 4 leg parts + a shared PointNet++ per part."""

    points_per_part: int = 2048
    """fixed samples per leg part on the template (face id + barycentric)"""
    global_mlp: tuple[int, ...] = (64, 128, 256)
    """PointNet widths (posed xyz + normal in), SE on all but the last, then max-pool"""
    global_fc: int = 256
    sa_points: tuple[int, ...] = (512, 128, 32, 8)
    sa_radii: tuple[float, ...] = (0.1, 0.2, 0.4, 0.8)
    sa_nsample: int = 32
    sa_mlps: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128), (128, 128, 256), (256, 256, 256))

    @property
    def style_dim(self) -> int:
        """part code + global feature (512 in the paper)."""
        return self.sa_mlps[-1][-1] + self.global_fc


@dataclass
class GeneratorConfig:
    """G: K patch decoders (SpareNet style), AdaIN from the part style."""

    num_patches: int = 8
    """K; patch i uses leg part i // (K / 4)"""
    widths: tuple[int, ...] = (1026, 513, 256)
    """hidden widths of each patch decoder (2 -> widths -> 6)"""
    adain_hidden: int = 512
    se_reduction: int = 16
    condition_on_garment: bool = True
    """concatenate the garment's global code into the style (the reference leaves it unused)"""


@dataclass
class ModelConfig:
    pose: PoseEncoderConfig = field(default_factory=PoseEncoderConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    codes: CodeConfig = field(default_factory=CodeConfig)
    parts: PartEncoderConfig = field(default_factory=PartEncoderConfig)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    offset_scale: float = 0.01
    """residual_scaling of the reference (POP uses 0.02 on vtransf instead)"""
    part_sample_seed: int = 0
    motion: bool = False
    """the body's vertex velocity (m/s, this frame's normalised frame; from the previous frame) as 3
    more input channels of the pose encoder and the generator's part encoder: a skirt's swing depends
    on how the legs move, not only on where they are (not in the paper; zero velocity = a still pose)"""
    motion_scale: float = 1.0
    """the velocity is multiplied by this inside the model (the inputs stay m/s): a pose-only
    checkpoint resumed into a motion model starts with zero velocity weights, and Adam moves a weight
    by about the learning rate a step whatever its input's size, so a larger scale lets the velocity
    matter sooner (the pilot at 1.0 left those weights ~40x smaller than the others')"""
    motion_lag: float = 0.0
    """seconds back to the body the velocity is taken from: 0 = the previous frame; e.g. 1/3 = the
    average velocity over the last third of a second (the skirt carries its swing that long: the swing
    check in docs/RESULTS.md).  A bundle records it; the service's streams keep that much history and
    a client sends the body that long before as ``previous_vertices`` with its ``dt``"""


@dataclass
class LossConfig:
    """Loss weights (reference code values unless noted)."""

    w_cd: float = 1e4
    w_nml: float = 1.0
    nml_start: float = 0.4
    """fraction of training after which the normal loss is on (reference: epoch 400 of 1000)"""
    nml_pre_factor: float = 1e-6
    """the normal loss is multiplied by this before ``nml_start`` (reference code)"""
    nml_bidirectional: bool = True
    w_reg: float = 2e3
    """offset L2.  The supplement says 2e3, the released code 1e4; the issue asks for 2e3."""
    w_latent: float = 1.0
    w_collision: float = 2e-2
    """the supplement's 2e-2 (the code uses 0.025); the issue asks for 2e-2"""
    collision_margin: float = 0.005
    """only penetration deeper than this (metres) is penalised"""
    w_expansion: float = 0.0
    """generator: MSN's expansion penalty (lattice edges of a patch longer than ``expansion_factor`` x
    the patch's mean edge, their excess in metres, averaged over the edges); 0 = off (the reference
    has none; its generated points stretch over gaps, a spacing CV ~1.8x the scan's here)"""
    expansion_factor: float = 1.5
    w_balance: float = 0.0
    """generator: patch balance (the variance of the log patch areas across a sample's patches,
    ``models.losses.balance_loss``): equal areas are equal densities; 0 = off (the reference has none)"""
    w_spacing: float = 0.0
    """generator: repulsion of crowded generated points (``models.losses.spacing_loss``: each point
    nearer its nearest generated neighbour than the sample's mean spacing, squared shortfall
    relative to that mean), over all patches -- the only term that sees patches crowding one
    another; 0 = off (the reference has none)"""
    w_far: float = 0.0
    """generator: a Euclidean hinge on generated points farther than ``far_margin`` from the scan
    (``models.losses.far_loss``, m^2 like the chamfer terms): a far point pays its whole excess
    whichever way it is off, where the point-to-plane term charges a point past the hem little;
    0 = off (the reference has none)"""
    far_margin: float = 0.015
    area_weighted: bool = False
    """generator: weight each generated point's prediction -> scan term by the lattice area it stands
    for (``models.losses.lattice_point_weights``), as if the garment were sampled evenly over its
    surface; a stretched region (few points, much surface) then costs what its surface is wrong by,
    which is what an even sampling plan serves (``export.sampling_plan``).  False: per point (the
    reference)"""
    nn_chunk: int = 4096


@dataclass
class TrainConfig:
    batch_size: int = 8
    steps: int = 0
    """total optimiser steps; 0 means ``epochs`` x batches per epoch"""
    epochs: int = 1000
    lr_deformer: float = 3e-4
    lr_generator: float = 5e-4
    lr_codes: float = 5e-4
    lr_schedule: Literal["constant", "cosine", "step"] = "constant"
    """after the warmup: constant, cosine decay to ``lr_final_fraction``, or step decay
    (x ``lr_step_gamma`` at each fraction of ``lr_step_at``)"""
    lr_final_fraction: float = 0.1
    """cosine schedule: final lr as a fraction of the initial one"""
    lr_warmup: float = 0.0
    """fraction of the total steps over which the lr ramps linearly from ~0 to its initial value"""
    lr_step_at: tuple[float, ...] = (0.6, 0.85)
    """step schedule: fractions of the total steps at which the lr is multiplied by ``lr_step_gamma``"""
    lr_step_gamma: float = 0.3
    grad_clip: float = 0.1
    flip_prob: float = 0.5
    motion_only: bool = False
    """``model.motion``: train only the velocity columns of the input layers (everything else and the
    BatchNorm statistics frozen): what reading the motion adds to a fixed pose-only model"""
    zero_velocity_prob: float = 0.1
    """``model.motion``: share of samples trained with zero velocity (a still pose, what a client
    without the previous frame sends)"""
    body_points: int = 0
    """body points decoded per sample per step (random subset); 0 = all allowed points"""
    gt_points: int = 0
    """GT scan points per sample per step (random subset); 0 = 40000 (padded by repetition)"""
    coverage_points: int = 0
    """hybrid: region-2 body points decoded per sample per step for the per-frame coverage rule
    (drape/coverage.py): those the generated garment leaves uncovered join the loss, as served; 0 = off"""
    generated_points: int = 16384
    """generator points per sample in training (grid size x K)"""
    plan_sampling: bool = False
    """train the generator on even sampling plans (drape export --even-sampling's, rebuilt from the
    model every ``plan_every`` steps) instead of its regular grid: the loss sees the points a plan
    bundle serves (:meth:`models.networks.Generator.forward_plan`); BatchNorm at its running statistics"""
    plan_every: int = 400
    """``plan_sampling``: steps between rebuilding the plans from the model being trained"""
    plan_grid_share: float = 0.0
    """``plan_sampling``: the plans' ``--plan-grid-share`` (0: all even)"""
    seed: int = 42
    log_every: int = 10
    """log.csv rows average this many steps (log.jsonl has every step)"""
    checkpoint_every: int = 500
    eval_every: int = 0
    """held-out CD on ``eval_frames`` test frames every this many steps (and at the end); 0 = never"""
    eval_frames: int = 4
    """test frames of the held-out check, evenly spaced over the test split"""
    num_workers: int = 0
    """data-loader worker processes (1 thread each); 0 loads in the training process"""
    threads: int = 0
    """torch CPU threads per process; 0 = the CPUs this process may use, divided among the local processes"""
    autocast: Literal["off", "bf16"] = "off"
    """mixed precision of the forward pass (``torch.autocast``, CPU with AMX or CUDA); losses in fp32"""
    variant: Variant = "hybrid"
    """the model variant trained: ``hybrid`` (decoder + generator + cut map), ``deform-only``, ``no-cutmap``"""
    garments: tuple[str, ...] = ()
    """garment names trained together (one code set each); empty = every garment of the dataset"""
    device: str = ""
    """``cpu`` | ``cuda`` | ``cuda:N``; empty = CUDA when torch sees it, else the CPU"""


@dataclass
class EvalConfig:
    num_points: int = 47911
    """output points after farthest point sampling (POP protocol)"""
    generated_points: int = 0
    """generator points at evaluation; 0 = the garment's ``num_generated``"""


@dataclass
class Config:
    preset: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


# ------------------------------------------------------------------------------------- presets


def paper() -> Config:
    """FreeCloth's released configuration."""
    return Config(preset="paper")


def cpu() -> Config:
    """A 2-core CPU preset: 1.36 M parameters (+0.88 M codes for 4 garments), 3.3 GFLOPs a frame.

    Smaller than ``paper`` everywhere the compute goes: fewer SA centroids and neighbours,
    narrower decoder (128) and patch decoders (256/128/64), 512 samples per leg part, small codes
    (global 32, local 16 per vertex: 4 garments x 13718 vertices x 16 x 4 B = 3.5 MB), and random
    subsets of 6000 body points / 8000 GT points per sample per step through the decoder and the
    loss (the generator's 4096 points all reach the loss), batch 4, fp32 (bf16 autocast is an
    option, ``--autocast bf16``), one loader worker, threads = the CPUs.  Schedule (docs/TRAINING.md says why): 4000 steps
    (~14 epochs of the 1,109 default training frames), lr 1e-3 (codes 2e-3: each garment's codes
    see a quarter of the batch) with a 2 % linear warmup and a cosine decay to 5 %, the normal
    loss off (weight 0) until 30 % of the steps, then 1.  Step cost: docs/TRAINING.md.
    Evaluation uses each garment's ``num_generated`` (the generator's grid is an input, so it can
    be denser than in training).
    """
    return Config(
        preset="cpu",
        model=ModelConfig(
            pose=PoseEncoderConfig(
                sa_points=(1024, 256, 64, 16),
                sa_nsample=16,
                sa_mlps=((32, 32, 64), (64, 64, 128), (128, 128, 128), (128, 128, 256)),
                fp_mlps=((128, 128), (128, 128), (128, 64), (64, 64)),
            ),
            decoder=DecoderConfig(width=128),
            codes=CodeConfig(global_dim=32, local_dim=16),
            parts=PartEncoderConfig(
                points_per_part=512,
                global_mlp=(64, 128, 128),
                global_fc=128,
                sa_points=(128, 32, 8, 4),
                sa_nsample=16,
                sa_mlps=((32, 32, 64), (64, 64, 128), (128, 128, 128), (128, 128, 128)),
            ),
            generator=GeneratorConfig(widths=(256, 128, 64), adain_hidden=256),
        ),
        train=TrainConfig(
            batch_size=4,
            steps=4000,
            lr_deformer=1e-3,
            lr_generator=1e-3,
            lr_codes=2e-3,
            lr_schedule="cosine",
            lr_warmup=0.02,
            lr_final_fraction=0.05,
            body_points=6000,
            coverage_points=1500,
            gt_points=8000,
            generated_points=4096,
            log_every=10,
            checkpoint_every=100,
            eval_every=250,
            eval_frames=4,
            num_workers=1,
            autocast="off",  # bf16 measured no faster here yet (docs/TRAINING.md); --autocast bf16 to try
        ),
        loss=LossConfig(nml_start=0.3, nml_pre_factor=0.0),
        eval=EvalConfig(num_points=47911),
    )


def realtime() -> Config:
    """The ``cpu`` preset cut down for 30 frames a second on 2 CPU cores (issue 10).

    Where a served frame's time goes on the ``cpu`` preset (OpenVINO, 1 thread per graph, the
    generator beside the encoder + decoder): the shape decoder's 11 layers of width 128 over ~20k
    body points and the generator's patch decoders (256/128/64) over 32,768 points.  Here: pose
    code 32 wide, a decoder of width 64 with ReLU instead of softplus, 2 shared layers + the skip
    layer and 1 hidden layer per head (7 layers), patch decoders 128/64/32 with AdaIN hidden 128.
    Same data and schedule as ``cpu``; the generator is trained at the density it serves (16,384
    points a sample against 16,000 scan points, not ``cpu``'s 4,096 against 8,000): at 3,200 steps
    that was CD 6.39 -> 6.02, NML 1.52 -> 1.34 and leg holes 6.0 -> 2.4 % through the service, for
    ~1.3x the step time (docs/RESULTS.md; the default bundle was fine-tuned so).  What the preset
    costs in accuracy is measured in docs/RESULTS.md; its speed in docs/PERFORMANCE.md.  The default
    bundle's generator was then distilled to patch decoders of 64/32/32 (``drape distill``; its
    run's config records those widths, the preset keeps these).
    """
    cfg = cpu()
    cfg.preset = "realtime"
    m = cfg.model
    m.pose.fp_mlps = ((128, 128), (128, 128), (128, 64), (64, 32))
    m.decoder = DecoderConfig(width=64, trunk_layers=2, head_layers=1, activation="relu")
    m.generator = GeneratorConfig(widths=(128, 64, 32), adain_hidden=128)
    cfg.train.generated_points = 16384
    cfg.train.gt_points = 16000
    return cfg


def smoke() -> Config:
    """Tiny: a few steps on the toy template (a few hundred vertices)."""
    return Config(
        preset="smoke",
        model=ModelConfig(
            pose=PoseEncoderConfig(
                sa_points=(64, 32, 16, 8),
                sa_radii=(0.1, 0.2, 0.4, 0.8),
                sa_nsample=8,
                sa_mlps=((16, 16), (16, 32), (32, 32), (32, 32)),
                fp_mlps=((32,), (32,), (32,), (16,)),
            ),
            decoder=DecoderConfig(width=32),
            codes=CodeConfig(global_dim=8, local_dim=4),
            parts=PartEncoderConfig(
                points_per_part=64,
                global_mlp=(16, 32),
                global_fc=16,
                sa_points=(16, 8, 4, 2),
                sa_nsample=4,
                sa_mlps=((16,), (16,), (16,), (16,)),
            ),
            generator=GeneratorConfig(num_patches=8, widths=(32, 16), adain_hidden=32, se_reduction=4),
        ),
        train=TrainConfig(
            batch_size=2,
            steps=4,
            lr_deformer=1e-3,
            lr_generator=1e-3,
            lr_codes=1e-3,
            body_points=256,
            gt_points=512,
            generated_points=128,
            log_every=1,
            checkpoint_every=2,
        ),
        eval=EvalConfig(num_points=600, generated_points=128),
    )


PRESETS = {"paper": paper, "cpu": cpu, "realtime": realtime, "smoke": smoke}


def preset(name: str) -> Config:
    """A fresh copy of a named preset."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]()


# --------------------------------------------------------------------------------- (de)serialise


def to_dict(cfg: Config) -> dict[str, Any]:
    """A plain (JSON-able) nested dict."""
    return dataclasses.asdict(cfg)


def from_dict(d: dict[str, Any], cls: type = Config) -> Any:
    """Inverse of :func:`to_dict`; unknown keys raise, missing keys take their defaults."""
    import typing

    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    kwargs = {}
    for k, v in d.items():
        t = hints[k]
        if dataclasses.is_dataclass(t):
            kwargs[k] = from_dict(v, t)
        else:
            kwargs[k] = _to_tuples(v) if isinstance(v, list) else v
    return cls(**kwargs)


def _to_tuples(v):
    return tuple(_to_tuples(x) if isinstance(x, list) else x for x in v)


def override(cfg: Config, path: str, value: str) -> None:
    """Set ``cfg.<path>`` (e.g. ``"train.batch_size"``) from a string, parsed by the field's type."""
    import ast

    obj = cfg
    parts = path.split(".")
    for p in parts[:-1]:
        obj = getattr(obj, p)
    if not hasattr(obj, parts[-1]):
        raise ValueError(f"no config field {path!r}")
    old = getattr(obj, parts[-1])
    if isinstance(old, str):
        new: Any = value
    else:
        new = ast.literal_eval(value)
        if isinstance(old, float) and isinstance(new, int):
            new = float(new)
    setattr(obj, parts[-1], new)
