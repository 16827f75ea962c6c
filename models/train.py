"""``drape train``: train the hybrid model (single process or ``torchrun`` DDP, unchanged).

    drape train --preset cpu --data DIR --out RUN [--variant hybrid|deform-only|no-cutmap]
                [--garments A B ...] [--steps N | --epochs N] [--seed S] [--resume]
                [--set train.batch_size=2 ...] [--threads T] [--device cpu|cuda] [--autocast off|bf16]
    drape train --plot --out RUN [--png FILE]        # loss and held-out CD against steps

    torchrun --nproc_per_node=2 -m drape.cli train ...     # DDP (gloo on CPU, nccl on GPU)

A run folder holds ``checkpoint.pt`` (model, optimiser, step, the resolved config as a dict,
variant, garments, template id and digest: what ``--resume`` needs), ``weights.pt`` (the same
without the optimiser and without the template tables, fp32: the small copy to commit;
:func:`load_run` and ``--resume`` accept it alone), ``template.npz`` (the template the model was
built on), ``tables.npz`` (its index tables, :mod:`models.precompute`), ``config.json``,
``log.csv`` (averages every ``log_every`` steps) and ``log.jsonl`` (one line per step with every
loss term, the lr and the normal weight, and ``"kind": "eval"`` lines with the held-out metrics
every ``eval_every`` steps).  :func:`load_run` rebuilds the model from a run folder alone.

The batch size of the config is the global batch: each of N processes takes batch_size // N.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from drape.template import BodyTemplate

from .config import VARIANTS, Config, from_dict, override, preset, to_dict
from .data import FrameDataset, Garment, collate, list_garments, load_garment, load_template
from .losses import apply_coverage, normal_weight, total_loss
from .networks import DrapeModel, count_parameters, table_buffer_keys, unit_grid
from .precompute import load_or_compute, template_digest

CHECKPOINT_VERSION = 1
LOG_FIELDS = ["step", "epoch", "loss", "cd", "m2s", "s2m", "nml", "reg", "latent", "collision", "lr", "sec_per_step"]


# --------------------------------------------------------------------------------------- model io


def build_model(cfg: Config, tpl: BodyTemplate, garments: list[Garment], variant: str = "hybrid",
                tables: dict | None = None, cache: str | Path | None = None) -> DrapeModel:
    """A fresh model for a template and garments (index tables computed or read from ``cache``)."""
    if tables is None:
        tables = load_or_compute(tpl, cfg.model, cache)
    labels = np.stack([g.labels for g in garments])
    return DrapeModel(cfg.model, tables, tpl.num_verts, labels, [g.num_generated for g in garments], variant)


def load_run(run: str | Path, map_location: str | torch.device = "cpu") -> tuple[DrapeModel, dict]:
    """Rebuild a trained model from a run folder (``checkpoint.pt`` + ``template.npz``).

    Returns:
        the model in ``eval()`` mode and the checkpoint dict (keys: config, variant, garments,
        template_id, template_digest, step, ...; ``ckpt["cfg"]`` is the :class:`Config`,
        ``ckpt["template"]`` the :class:`BodyTemplate`).
    """
    run = Path(run)
    ckpt = read_checkpoint(run, map_location)
    tpl = BodyTemplate.load(run / "template.npz")
    if template_digest(tpl) != ckpt["template_digest"]:
        raise ValueError(f"{run}/template.npz does not match the checkpoint's template digest")
    cfg = from_dict(ckpt["config"])
    labels = ckpt["model"]["cut_labels"].numpy()
    garments = [Garment(g["name"], int(g["num_generated"]), labels[i], g.get("meta", {}))
                for i, g in enumerate(ckpt["garments"])]
    model = build_model(cfg, tpl, garments, ckpt["variant"], cache=run / "tables.npz")
    load_weights(model, ckpt["model"])
    model.eval()
    ckpt["cfg"], ckpt["template"] = cfg, tpl
    return model, ckpt


WEIGHTS = "weights.pt"


def read_checkpoint(run: Path, map_location: str | torch.device = "cpu") -> dict:
    """``run/checkpoint.pt``, else the weights-only ``run/weights.pt`` (no ``optimizer`` key)."""
    path = run / "checkpoint.pt"
    if not path.exists() and (run / WEIGHTS).exists():
        path = run / WEIGHTS
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: checkpoint version {ckpt.get('version')} != {CHECKPOINT_VERSION}")
    return ckpt


#: the first layers that read the per-vertex input: ``model.motion`` appends 3 velocity channels to it
MOTION_INPUT_WEIGHTS = ("pose_encoder.sa.0.0.linear.weight", f"pose_encoder.fp.{{last}}.0.linear.weight",
                        "generator.part_encoder.global_mlp.0.linear.weight",
                        "generator.part_encoder.sa.0.0.linear.weight")


def motion_input_keys(model: DrapeModel) -> list[str]:
    """:data:`MOTION_INPUT_WEIGHTS` of ``model`` (the pose encoder's last propagation filled in)."""
    last = len(model.pose_encoder.fp) - 1
    return [k.format(last=last) for k in MOTION_INPUT_WEIGHTS]


def pad_motion_inputs(model: DrapeModel, state: dict) -> tuple[dict, list[str]]:
    """A pose-only state dict made loadable into a ``model.motion`` model: the velocity's 3 input
    columns of :data:`MOTION_INPUT_WEIGHTS` added as zeros, so the model starts as the pose-only one
    (the velocity is appended last to each layer's input).  Returns (state, padded keys)."""
    if not model.cfg.motion:
        return state, []
    own = model.state_dict()
    state, padded = dict(state), []
    for key in motion_input_keys(model):
        if key not in state or key not in own:
            continue
        w, want = state[key], own[key]
        if w.shape == want.shape:
            continue
        if w.dim() != 2 or w.shape[0] != want.shape[0] or w.shape[1] + 3 != want.shape[1]:
            raise RuntimeError(f"{key}: the checkpoint's {tuple(w.shape)} cannot become {tuple(want.shape)}")
        state[key] = torch.cat([w, torch.zeros(w.shape[0], 3, dtype=w.dtype)], 1)
        padded.append(key)
    return state, padded


def load_weights(model: DrapeModel, state: dict) -> list[str]:
    """Load a state dict; a weights-only one may lack the template-table buffers (the model's own,
    built from the run's template, stay), nothing else.  A pose-only state goes into a motion model
    through :func:`pad_motion_inputs`; returns the keys it padded."""
    state, padded = pad_motion_inputs(model, state)
    missing, unexpected = model.load_state_dict(state, strict=False)
    bad = sorted(set(missing) - table_buffer_keys(model)) + sorted(unexpected)
    if bad:
        raise RuntimeError(f"checkpoint does not match the model: missing or unexpected keys {bad[:8]}")
    return padded


def save_checkpoint(path: Path, model: DrapeModel, optimizer, step: int, epoch: int, cfg: Config,
                    garments: list[Garment], tpl: BodyTemplate, batch_in_epoch: int = 0) -> None:
    """Write ``path`` atomically, and beside it ``weights.pt``: the same without the optimiser and
    the template tables, fp32 (about a third of the size; what a repository keeps next to a
    bundle).  ``batch_in_epoch`` batches of ``epoch`` are done (resume skips them)."""
    state = {
        "version": CHECKPOINT_VERSION,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "step": step,
        "epoch": epoch,
        "batch_in_epoch": batch_in_epoch,
        "config": to_dict(cfg),
        "variant": model.variant,
        "garments": [g.to_json() for g in garments],
        "template_id": tpl.template_id,
        "template_digest": template_digest(tpl),
        "torch_rng": torch.get_rng_state(),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    tables = table_buffer_keys(model)
    small = dict(state, model={k: (v.float() if v.is_floating_point() else v).cpu()
                               for k, v in state["model"].items() if k not in tables})
    del small["optimizer"], small["torch_rng"]
    wtmp = path.with_name(WEIGHTS + ".tmp")
    torch.save(small, wtmp)
    tmp.replace(path)
    wtmp.replace(path.with_name(WEIGHTS))


def motion_columns(model: DrapeModel) -> list[torch.nn.Parameter]:
    """The weights of :data:`MOTION_INPUT_WEIGHTS` in ``model`` (its velocity columns are the last 3)."""
    named = dict(model.named_parameters())
    return [named[k] for k in motion_input_keys(model) if k in named]


def train_mode(model: DrapeModel, cfg: Config) -> None:
    """``model.train()``; with ``train.motion_only`` the BatchNorm statistics stay frozen (eval)."""
    model.train()
    if cfg.train.motion_only:
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.eval()


def training_plans(model: DrapeModel, data: Path, tpl, garment_names: list[str], cfg: Config,
                   device: torch.device, frames: int = 8) -> dict[int, tuple]:
    """``train.plan_sampling``: each garment's even sampling plan of ``train.generated_points``
    points, built from the model being trained as ``drape export --even-sampling`` builds it
    (:func:`export.sampling_plan.build` on ``frames`` of its training frames, seeded), with the
    statistics grid of the training grid -> {garment index: (query (R, Mq, 2), query_patch (R,),
    keep (n,)) tensors on ``device``, the statistics grid (S, 2)}.  The model is decoded in eval
    mode and left as :func:`train_mode` has it when it was training."""
    from drape.sampling import stats_grid
    from export.sampling_plan import build, training_poses

    t = cfg.train
    K = model.generator.K
    stats = stats_grid(max(1, t.generated_points // K))
    was = model.training
    model.eval()
    plans = {}
    with torch.no_grad():
        codes = model.codes(torch.arange(len(garment_names), device=device))[0].float().cpu().numpy()
    for gi, name in enumerate(garment_names):
        posed = training_poses(data, name, tpl, frames, seed=gi)
        if posed is None:
            continue
        p = build(model.generator, posed, codes[gi], t.generated_points, stats, grid_share=t.plan_grid_share)
        plans[gi] = tuple(torch.from_numpy(a).to(device) for a in (p.query, p.query_patch, p.keep))
    if was:
        train_mode(model, cfg)
    return {"plans": plans, "stats": torch.from_numpy(stats).to(device)}


def plan_generator_outputs(model: DrapeModel, batch: dict, plans: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """``train.plan_sampling``: the generator's points and normals (B, n, 3) of a batch on its
    garments' plans (:func:`training_plans`), one generator call per garment in the batch."""
    garment = batch["garment"]
    # the part styles of the whole batch at once (their BatchNorm takes the batch's statistics)
    params = model.generator._params(batch["posed_verts"], model.codes(garment)[0], batch.get("velocity"))
    pts = [None] * len(garment)
    nrm = [None] * len(garment)
    for gi in torch.unique(garment).tolist():
        rows = torch.nonzero(garment == gi).flatten()
        q, qp, keep = plans["plans"][gi]
        p, n = model.generator.plan_points(params[rows], plans["stats"], q, qp)
        p, n = p[:, keep], n[:, keep]
        for j, r in enumerate(rows.tolist()):
            pts[r], nrm[r] = p[j], n[j]
    return torch.stack(pts), torch.stack(nrm)


def make_optimizer(model: DrapeModel, cfg: Config) -> torch.optim.Optimizer:
    """Adam with the reference's groups: deformer 3e-4, generator 5e-4, codes 5e-4 (paper preset).

    ``train.motion_only`` (a ``model.motion`` model): only the velocity columns of the motion input
    layers train, at ``lr_deformer``; every other parameter is frozen (``requires_grad`` off, the
    other columns' gradients zeroed), so what changes is what reading the motion adds."""
    t = cfg.train
    if t.motion_only:
        if not cfg.model.motion:
            raise ValueError("train.motion_only needs model.motion=True")
        weights = motion_columns(model)
        for p in model.parameters():
            p.requires_grad_(False)
        for w in weights:
            w.requires_grad_(True)
            m = torch.zeros_like(w)
            m[:, -3:] = 1.0
            w.register_hook(lambda g, m=m: g * m)
        return torch.optim.Adam([{"params": weights, "lr": t.lr_deformer, "name": "motion",
                                  "initial_lr": t.lr_deformer}])
    groups = model.param_groups()
    lrs = {"deformer": t.lr_deformer, "generator": t.lr_generator, "codes": t.lr_codes}
    return torch.optim.Adam([{"params": p, "lr": lrs[k], "name": k, "initial_lr": lrs[k]}
                             for k, p in groups.items() if p])


def lr_factor(cfg: Config, step: int, total: int) -> float:
    """Multiplier of every group's initial lr at ``step`` of ``total``: a linear warmup over the
    first ``lr_warmup`` of the steps, then constant, cosine (to ``lr_final_fraction``) or step
    decay (x ``lr_step_gamma`` at each fraction in ``lr_step_at``)."""
    t = cfg.train
    total = max(total, 1)
    warm = int(round(t.lr_warmup * total))
    if step < warm:
        return (step + 1) / (warm + 1)
    if t.lr_schedule == "constant":
        return 1.0
    if t.lr_schedule == "step":
        return t.lr_step_gamma ** sum(step >= f * total for f in t.lr_step_at)
    if t.lr_schedule != "cosine":
        raise ValueError(f"train.lr_schedule must be constant, cosine or step, got {t.lr_schedule!r}")
    f = t.lr_final_fraction
    x = min((step - warm) / max(total - warm, 1), 1.0)
    return f + (1 - f) * 0.5 * (1 + math.cos(math.pi * x))


def schedule(cfg: Config, step: int, total: int) -> dict[str, float]:
    """What the schedule sets for ``step`` (0-based) of ``total``: lr factor and normal-loss weight."""
    return {"lr_factor": lr_factor(cfg, step, total), "w_nml": normal_weight(cfg.loss, step / max(total, 1))}


def resolve_device(name: str | None, local_rank: int = 0) -> torch.device:
    """``cpu``, ``cuda`` (this process's GPU under torchrun) or None (cuda when available)."""
    name = name or ("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise SystemExit("drape train: --device cuda, but torch sees no CUDA device "
                             f"(torch {torch.__version__}; the CPU wheel has no CUDA)")
        return torch.device(name if ":" in name else f"cuda:{local_rank}")
    if name != "cpu":
        raise SystemExit(f"drape train: --device must be cpu or cuda, got {name!r}")
    return torch.device("cpu")


def autocast(cfg: Config, device: torch.device):
    """The forward pass's mixed-precision context (``train.autocast``: off or bf16)."""
    if cfg.train.autocast == "off":
        return contextlib.nullcontext()
    if cfg.train.autocast != "bf16":
        raise ValueError(f"train.autocast must be off or bf16, got {cfg.train.autocast!r}")
    return torch.autocast(device.type, dtype=torch.bfloat16)


def cpu_threads(cfg: Config, requested: int | None = None) -> int:
    """Torch threads per process: ``--threads``, else ``train.threads``, else the CPUs this
    process may run on divided among the processes of this machine (torchrun's LOCAL_WORLD_SIZE)."""
    if requested:
        return requested
    if cfg.train.threads:
        return cfg.train.threads
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    local = int(os.environ.get("LOCAL_WORLD_SIZE", os.environ.get("WORLD_SIZE", "1")))
    return max(1, cpus // max(local, 1))


def _one_thread_worker(_: int) -> None:
    torch.set_num_threads(1)  # loader workers: numpy work, never a second pool of torch threads


# --------------------------------------------------------------------------------------- cli


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="cpu", help="paper | cpu | realtime | smoke (default cpu)")
    p.add_argument("--data", help="dataset folder (template.npz + <garment>/...); required unless --plot")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--variant", choices=VARIANTS, help="train.variant (default: the preset's, hybrid)")
    p.add_argument("--garments", nargs="+", help="train.garments (default: all of the dataset)")
    p.add_argument("--steps", type=int, help="total optimiser steps (overrides the preset)")
    p.add_argument("--epochs", type=int, help="epochs (used when no step count is set)")
    p.add_argument("--seed", type=int, help="random seed (default: the preset's)")
    p.add_argument("--resume", action="store_true", help="continue from RUN/checkpoint.pt")
    p.add_argument("--stop-after", type=int, default=0, metavar="N",
                   help="stop (with a checkpoint) after N steps of this invocation; continue with --resume")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. train.batch_size=2 (repeatable)")
    p.add_argument("--threads", type=int,
                   help="torch CPU threads per process (default: train.threads, else the available CPUs / processes)")
    p.add_argument("--device", help="train.device: cpu | cuda (default: cuda when available)")
    p.add_argument("--autocast", choices=["off", "bf16"], help="mixed precision (default: the preset's train.autocast)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--plot", action="store_true",
                   help="do not train: draw RUN/log.jsonl (loss and held-out CD against steps) as a PNG")
    p.add_argument("--png", help="with --plot: the PNG to write (default RUN/training.png)")


def apply_sets(cfg: Config, sets: list[str]) -> Config:
    """``--set KEY=VALUE`` overrides applied to ``cfg`` (a preset's, or a resumed run's stored one)."""
    for kv in sets:
        if "=" not in kv:
            raise SystemExit(f"--set expects KEY=VALUE, got {kv!r}")
        k, v = kv.split("=", 1)
        override(cfg, k.strip(), v.strip())
    return cfg


def resolve_config(args: argparse.Namespace) -> Config:
    cfg = apply_sets(preset(args.preset), args.set)
    if args.steps is not None:
        cfg.train.steps = args.steps
    if args.epochs is not None:
        cfg.train.epochs = args.epochs
        if args.steps is None:
            cfg.train.steps = 0
    if args.seed is not None:
        cfg.train.seed = args.seed
    if getattr(args, "autocast", None):
        cfg.train.autocast = args.autocast
    if getattr(args, "variant", None):
        cfg.train.variant = args.variant
    if getattr(args, "garments", None):
        cfg.train.garments = tuple(args.garments)
    if getattr(args, "device", None):
        cfg.train.device = args.device
    if cfg.train.variant not in VARIANTS:
        raise SystemExit(f"drape train: train.variant must be one of {', '.join(VARIANTS)}, got {cfg.train.variant!r}")
    return cfg


def run(args: argparse.Namespace) -> int:
    if args.plot:
        from .train_plot import plot_run

        png = plot_run(args.out, args.png)
        print(f"drape train --plot: {png}")
        return 0
    if not args.data:
        raise SystemExit("drape train: --data is required (unless --plot)")
    return train(args)


# --------------------------------------------------------------------------------------- training


def _dist() -> tuple[int, int, int]:
    """(rank, world size, local rank); initialises the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        return dist.get_rank(), world, int(os.environ.get("LOCAL_RANK", "0"))
    return 0, 1, 0


def heldout_frames(data: str | Path, tpl: BodyTemplate, garment_names: list[str], n: int,
                   motion: bool = False, motion_lag: float = 0.0) -> tuple:
    """(test dataset, ``n`` item indices evenly spaced over it), or (None, []) without a test split."""
    if n <= 0:
        return None, []
    try:
        ds = FrameDataset(data, "test", tpl, garment_names, motion=motion, motion_lag=motion_lag)
    except FileNotFoundError:
        return None, []
    return ds, sorted({int(i) for i in np.linspace(0, len(ds) - 1, min(n, len(ds)))})


def heldout_metrics(model: DrapeModel, ds: FrameDataset, indices: list[int], cfg: Config,
                    device: torch.device) -> dict:
    """``drape eval``'s metrics (:func:`models.evaluate.predict`, the same point selection,
    :func:`drape.metrics.frame_metrics`) on a few test frames, fp32, in reported units
    (cd x1e-4 m^2, nml x1e-1).  Leaves the model in train mode."""
    from drape.metrics import frame_metrics, summarise

    from .predict import FAIR_POINTS, predict, select_points

    was_training = model.training
    model.eval()
    rows = []
    try:
        for i in indices:
            s = ds[i]
            gi = s["garment"]
            pred = select_points(predict(model, s, gi, cfg.eval.generated_points or None, device),
                                 min(cfg.eval.num_points, FAIR_POINTS))
            rows.append(frame_metrics(pred, s["scan_pc"], s["scan_n"], ds.tpl.points_on(s["posed_verts"]),
                                      model.cut_labels[gi].cpu().numpy()))
    finally:
        if was_training:
            train_mode(model, cfg)
    out = summarise(rows)
    return {k: out[k] for k in ("cd", "nml", "loose_cd", "loose_nml", "uniformity", "frames") if k in out}


def _open_jsonl(path: Path, resume_step: int | None):
    """log.jsonl for appending; on resume the lines past the checkpoint's step are dropped (they
    were logged by the interrupted run after its last checkpoint and are trained again)."""
    if resume_step is None or not path.exists():
        return open(path, "w")
    keep = []
    for line in path.read_text().splitlines():
        try:
            if int(json.loads(line)["step"]) <= resume_step:
                keep.append(line)
        except (ValueError, KeyError):
            continue  # a line cut short by the interruption
    path.write_text("".join(x + "\n" for x in keep))
    return open(path, "a")


def train(args: argparse.Namespace) -> int:
    rank, world, local_rank = _dist()
    out = Path(args.out)
    ckpt_path = out / "checkpoint.pt"

    resume = None
    if ckpt_path.exists() or (out / WEIGHTS).exists():
        if not args.resume:
            print(f"drape train: {out} holds a checkpoint; pass --resume to continue it or choose another --out",
                  file=sys.stderr)
            return 2
        resume = read_checkpoint(out)
    if resume is not None:
        # on a resumed run --set changes the stored config (a fine-tune's weights, e.g. loss.w_expansion)
        cfg = apply_sets(from_dict(resume["config"]), args.set)
        if args.steps is not None:
            cfg.train.steps = args.steps
        if getattr(args, "autocast", None):
            cfg.train.autocast = args.autocast
        if getattr(args, "device", None):
            cfg.train.device = args.device
        # a run's variant and garments are fixed (checkpoints from before they lived in the config
        # carry them beside it)
        cfg.train.variant = resume["variant"]
        cfg.train.garments = tuple(g["name"] for g in resume["garments"])
    else:
        cfg = resolve_config(args)
        if not cfg.train.garments:
            cfg.train.garments = tuple(list_garments(args.data))
    variant, garment_names = cfg.train.variant, list(cfg.train.garments)
    device = resolve_device(cfg.train.device or None, local_rank)
    torch.set_num_threads(cpu_threads(cfg, args.threads))

    tpl = load_template(args.data)
    if resume is not None and template_digest(tpl) != resume["template_digest"]:
        raise SystemExit(f"drape train: the template of {args.data} differs from the run's")
    garments = [load_garment(args.data, g, tpl) for g in garment_names]
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        tpl.save(out / "template.npz")
        (out / "config.json").write_text(json.dumps(
            {"config": to_dict(cfg), "variant": variant, "garments": [g.to_json() for g in garments]}, indent=1))
    torch.manual_seed(cfg.train.seed + rank)
    tables = load_or_compute(tpl, cfg.model, out / "tables.npz" if rank == 0 else None)
    model = build_model(cfg, tpl, garments, variant, tables=tables).to(device)
    optimizer = make_optimizer(model, cfg)
    step, epoch = 0, 0
    if resume is not None:
        padded = load_weights(model, resume["model"])
        if padded and rank == 0:
            print(f"drape train: model.motion on a pose-only checkpoint: {len(padded)} input layers get zero "
                  "velocity columns (the model starts as the pose-only one); Adam's moments start afresh",
                  file=sys.stderr)
        if "optimizer" in resume and not padded:
            try:
                optimizer.load_state_dict(resume["optimizer"])
            except ValueError as e:  # another optimiser's state (drape distill's, over the generator only)
                if rank == 0:
                    print(f"drape train: the checkpoint's optimiser state does not fit this model's groups ({e}); "
                          "Adam's moments start afresh", file=sys.stderr)
        elif rank == 0 and not padded:  # (a padded model said so above)
            print(f"drape train: resuming from {out / WEIGHTS} (weights only): Adam's moments start afresh",
                  file=sys.stderr)
        step, epoch = int(resume["step"]), int(resume["epoch"])
        skip = int(resume.get("batch_in_epoch", 0))
    else:
        skip = 0

    t = cfg.train
    ds = FrameDataset(args.data, "train", tpl, garment_names, variant=variant, flip_prob=t.flip_prob,
                      gt_points=t.gt_points or 40000, body_points=t.body_points, seed=t.seed,
                      coverage_points=t.coverage_points, motion=cfg.model.motion,
                      zero_velocity_prob=t.zero_velocity_prob, motion_lag=cfg.model.motion_lag)
    per_proc = max(1, t.batch_size // world)
    if per_proc < 2 and variant != "deform-only":
        # the part encoder's global feature is BatchNorm'ed over the batch (reference layout)
        per_proc = 2
        if rank == 0:
            print(f"drape train: batch {t.batch_size} over {world} process(es) leaves 1 sample per process; "
                  f"using 2 (the part encoder normalises over the batch)", file=sys.stderr)
    sampler = torch.utils.data.DistributedSampler(ds, num_replicas=world, rank=rank, shuffle=True, seed=t.seed,
                                                  drop_last=len(ds) >= per_proc * world)
    # workers are made afresh each epoch (not persistent) so they see ds.set_epoch; an item is a
    # function of (seed, epoch, index) only, so the batches do not depend on the worker count
    loader = torch.utils.data.DataLoader(ds, batch_size=per_proc, sampler=sampler, collate_fn=collate,
                                         num_workers=t.num_workers, drop_last=len(ds) >= per_proc * world,
                                         worker_init_fn=_one_thread_worker if t.num_workers else None,
                                         pin_memory=device.type == "cuda",
                                         # workers fork from a clean server process, not from this one: a
                                         # process with other libraries' threads alive (OpenVINO's, Warp's)
                                         # can crash when forked (the whole suite segfaulted here)
                                         multiprocessing_context="forkserver" if t.num_workers else None)
    if len(loader) == 0:
        raise SystemExit(f"drape train: no training batches ({len(ds)} frames, {world} process(es))")
    total = t.steps or t.epochs * len(loader)
    grid = unit_grid(max(1, t.generated_points // cfg.model.generator.num_patches), device=device)
    lattice = None
    if model.generator is not None:
        from drape.bundle_format import grid_shape

        rows, cols = grid_shape(len(grid))
        lattice = (cfg.model.generator.num_patches, rows, cols) if rows * cols == len(grid) else None
    plans = None
    if t.plan_sampling and model.generator is not None:
        lattice = None  # the lattice terms (expansion, balance, area weights) need the regular grid
    test_ds, test_idx = heldout_frames(args.data, tpl, garment_names, t.eval_frames,
                                      cfg.model.motion, cfg.model.motion_lag) if t.eval_every and rank == 0 \
        else (None, [])

    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[local_rank] if device.type == "cuda" else None)
    if rank == 0:
        n_params = count_parameters(model) - count_parameters(model.codes)
        print(f"drape train: {variant}, preset {cfg.preset}, {len(garments)} garments, {len(ds)} frames, "
              f"{n_params / 1e6:.2f} M parameters (+{count_parameters(model.codes) / 1e6:.2f} M codes), "
              f"{world} process(es) x batch {per_proc}, steps {step} -> {total}, {device.type}"
              f"{'' if device.type != 'cpu' else f' x {torch.get_num_threads()} threads'}, "
              f"autocast {t.autocast}, {t.num_workers} loader worker(s)", flush=True)

    log_file = jsonl = None
    writer = None
    if rank == 0:
        new_log = not (out / "log.csv").exists() or resume is None
        log_file = open(out / "log.csv", "w" if new_log else "a", newline="")
        writer = csv.DictWriter(log_file, fieldnames=LOG_FIELDS, extrasaction="ignore")
        if new_log:
            writer.writeheader()
        jsonl = _open_jsonl(out / "log.jsonl", None if resume is None else step)
    bar = None
    if rank == 0 and not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=step, desc=f"train {variant}", dynamic_ncols=True)

    def held_out() -> None:
        if test_ds is None:
            return
        t_eval = time.time()
        m = heldout_metrics(model, test_ds, test_idx, cfg, device)
        jsonl.write(json.dumps({"kind": "eval", "step": step, "epoch": epoch, **m,
                                "sec": round(time.time() - t_eval, 3)}) + "\n")
        jsonl.flush()

    train_mode(model, cfg)
    acc: dict[str, float] = {}
    n_acc = 0
    t0 = t_step = time.time()
    done = skip  # batches of the current epoch already trained
    stop = min(total, step + args.stop_after) if getattr(args, "stop_after", 0) else total
    while step < stop:
        sampler.set_epoch(epoch)
        ds.set_epoch(epoch)
        for bi, batch in enumerate(loader):
            if bi < done:  # resuming inside an epoch: these batches were trained
                continue
            if step >= stop:
                break
            sch = schedule(cfg, step, total)
            for g in optimizer.param_groups:
                g["lr"] = g["initial_lr"] * sch["lr_factor"]
            batch = {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}
            idx = batch["point_idx"]
            if "cand_idx" in batch:  # the coverage candidates are decoded with the other body points
                idx = torch.cat([idx, batch["cand_idx"]], 1)
            if t.plan_sampling and model.generator is not None and (plans is None or step % t.plan_every == 0):
                plans = training_plans(model, Path(args.data), tpl, garment_names, cfg, device)
            with autocast(cfg, device):
                out_ = net(batch["cano_verts"], batch["posed_verts"], batch["vtransf"], batch["garment"],
                           idx, grid if model.generator is not None and plans is None else None, batch.get("velocity"))
                if plans is not None:
                    out_["gen_points"], out_["gen_normals"] = plan_generator_outputs(model, batch, plans)
            out_ = {k: v.float() for k, v in out_.items()}  # losses (nearest neighbours, sums) in fp32
            if "cand_idx" in batch:
                out_ = apply_coverage(out_, batch["point_idx"].shape[1])
            loss, logs = total_loss(out_, batch, cfg.loss, step / total, lattice)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
            optimizer.step()
            step += 1
            done = bi + 1
            for k, v in logs.items():
                acc[k] = acc.get(k, 0.0) + v
            n_acc += 1
            if rank == 0:
                now = time.time()
                jsonl.write(json.dumps({"kind": "train", "step": step, "epoch": epoch, **logs,
                                        "lr": optimizer.param_groups[0]["lr"], "w_nml": sch["w_nml"],
                                        "sec": round(now - t_step, 4)}) + "\n")
                t_step = now
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{logs['loss']:.3g}", cd=f"{logs['cd'] * 1e4:.2f}")
            if rank == 0 and (step % t.log_every == 0 or step == total):
                row = {k: v / n_acc for k, v in acc.items()}
                row.update(step=step, epoch=epoch, lr=optimizer.param_groups[0]["lr"],
                           sec_per_step=(time.time() - t0) / n_acc)
                writer.writerow(row)
                log_file.flush()
                jsonl.flush()
                acc, n_acc, t0 = {}, 0, time.time()
            if rank == 0 and t.eval_every and (step % t.eval_every == 0 or step == total):
                held_out()
                t_step = time.time()
            if rank == 0 and step % t.checkpoint_every == 0 and step < stop:
                jsonl.flush()
                save_checkpoint(ckpt_path, model, optimizer, step, epoch, cfg, garments, tpl, done)
        else:  # the epoch ran to its end
            epoch, done = epoch + 1, 0
            continue
        break  # total reached inside the epoch
    if rank == 0:
        save_checkpoint(ckpt_path, model, optimizer, step, epoch, cfg, garments, tpl, done)
        log_file.close()
        jsonl.close()
        if bar is not None:
            bar.close()
        print(f"drape train: {'done' if step >= total else 'stopped'}, {step} of {total} steps -> {ckpt_path}",
              flush=True)
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return 0
