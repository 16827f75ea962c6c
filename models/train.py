"""``drape train``: train the hybrid model (single process or ``torchrun`` DDP, unchanged).

    drape train --preset cpu --data DIR --out RUN [--variant hybrid|deform-only|no-cutmap]
                [--garments A B ...] [--steps N | --epochs N] [--seed S] [--resume]
                [--set train.batch_size=2 ...] [--threads T]

    torchrun --nproc_per_node=2 -m drape.cli train ...     # DDP (gloo on CPU, nccl on GPU)

A run folder holds ``checkpoint.pt`` (model, optimiser, step, the resolved config as a dict,
variant, garments, template id and digest), ``template.npz`` (the template the model was built
on), ``tables.npz`` (its index tables, :mod:`models.precompute`), ``config.json`` and ``log.csv``.
:func:`load_run` rebuilds the model from a run folder alone.

The batch size of the config is the global batch: each of N processes takes batch_size // N.
"""

from __future__ import annotations

import argparse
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
from .losses import total_loss
from .networks import DrapeModel, count_parameters, unit_grid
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
    ckpt = torch.load(run / "checkpoint.pt", map_location=map_location, weights_only=True)
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{run}/checkpoint.pt: checkpoint version {ckpt.get('version')} != {CHECKPOINT_VERSION}")
    tpl = BodyTemplate.load(run / "template.npz")
    if template_digest(tpl) != ckpt["template_digest"]:
        raise ValueError(f"{run}/template.npz does not match the checkpoint's template digest")
    cfg = from_dict(ckpt["config"])
    labels = ckpt["model"]["cut_labels"].numpy()
    garments = [Garment(g["name"], int(g["num_generated"]), labels[i], g.get("meta", {}))
                for i, g in enumerate(ckpt["garments"])]
    model = build_model(cfg, tpl, garments, ckpt["variant"], cache=run / "tables.npz")
    model.load_state_dict(ckpt["model"])
    model.eval()
    ckpt["cfg"], ckpt["template"] = cfg, tpl
    return model, ckpt


def save_checkpoint(path: Path, model: DrapeModel, optimizer, step: int, epoch: int, cfg: Config,
                    garments: list[Garment], tpl: BodyTemplate, batch_in_epoch: int = 0) -> None:
    """Write ``path`` atomically.  ``batch_in_epoch`` batches of ``epoch`` are done (resume skips them)."""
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
    tmp.replace(path)


def make_optimizer(model: DrapeModel, cfg: Config) -> torch.optim.Optimizer:
    """Adam with the reference's groups: deformer 3e-4, generator 5e-4, codes 5e-4 (paper preset)."""
    t = cfg.train
    groups = model.param_groups()
    lrs = {"deformer": t.lr_deformer, "generator": t.lr_generator, "codes": t.lr_codes}
    return torch.optim.Adam([{"params": p, "lr": lrs[k], "name": k, "initial_lr": lrs[k]}
                             for k, p in groups.items() if p])


def lr_factor(cfg: Config, step: int, total: int) -> float:
    if cfg.train.lr_schedule == "constant":
        return 1.0
    f = cfg.train.lr_final_fraction
    return f + (1 - f) * 0.5 * (1 + math.cos(math.pi * min(step / max(total, 1), 1.0)))


# --------------------------------------------------------------------------------------- cli


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="cpu", help="paper | cpu | smoke (default cpu)")
    p.add_argument("--data", required=True, help="dataset folder (template.npz + <garment>/...)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--variant", default="hybrid", choices=VARIANTS)
    p.add_argument("--garments", nargs="+", help="garment names (default: all of the dataset)")
    p.add_argument("--steps", type=int, help="total optimiser steps (overrides the preset)")
    p.add_argument("--epochs", type=int, help="epochs (used when no step count is set)")
    p.add_argument("--seed", type=int, help="random seed (default: the preset's)")
    p.add_argument("--resume", action="store_true", help="continue from RUN/checkpoint.pt")
    p.add_argument("--stop-after", type=int, default=0, metavar="N",
                   help="stop (with a checkpoint) after N steps of this invocation; continue with --resume")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. train.batch_size=2 (repeatable)")
    p.add_argument("--threads", type=int, help="torch CPU threads per process")
    p.add_argument("--device", help="cpu | cuda (default: cuda when available)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def resolve_config(args: argparse.Namespace) -> Config:
    cfg = preset(args.preset)
    for kv in args.set:
        if "=" not in kv:
            raise SystemExit(f"--set expects KEY=VALUE, got {kv!r}")
        k, v = kv.split("=", 1)
        override(cfg, k.strip(), v.strip())
    if args.steps is not None:
        cfg.train.steps = args.steps
    if args.epochs is not None:
        cfg.train.epochs = args.epochs
        if args.steps is None:
            cfg.train.steps = 0
    if args.seed is not None:
        cfg.train.seed = args.seed
    return cfg


def run(args: argparse.Namespace) -> int:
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


def train(args: argparse.Namespace) -> int:
    rank, world, local_rank = _dist()
    out = Path(args.out)
    ckpt_path = out / "checkpoint.pt"
    if args.threads:
        torch.set_num_threads(args.threads)
    elif world > 1 and not torch.cuda.is_available():
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // world))
    dev_name = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(f"cuda:{local_rank}" if dev_name == "cuda" else dev_name)

    resume = None
    if ckpt_path.exists():
        if not args.resume:
            print(f"drape train: {ckpt_path} exists; pass --resume to continue it or choose another --out",
                  file=sys.stderr)
            return 2
        resume = torch.load(ckpt_path, map_location="cpu", weights_only=True)
    if resume is not None:
        cfg = from_dict(resume["config"])
        if args.steps is not None:
            cfg.train.steps = args.steps
        variant = resume["variant"]
        garment_names = [g["name"] for g in resume["garments"]]
    else:
        cfg = resolve_config(args)
        variant = args.variant
        garment_names = args.garments or list_garments(args.data)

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
        model.load_state_dict(resume["model"])
        optimizer.load_state_dict(resume["optimizer"])
        step, epoch = int(resume["step"]), int(resume["epoch"])
        skip = int(resume.get("batch_in_epoch", 0))
    else:
        skip = 0

    t = cfg.train
    ds = FrameDataset(args.data, "train", tpl, garment_names, variant=variant, flip_prob=t.flip_prob,
                      gt_points=t.gt_points or 40000, body_points=t.body_points, seed=t.seed)
    per_proc = max(1, t.batch_size // world)
    if per_proc < 2 and variant != "deform-only":
        # the part encoder's global feature is BatchNorm'ed over the batch (reference layout)
        per_proc = 2
        if rank == 0:
            print(f"drape train: batch {t.batch_size} over {world} process(es) leaves 1 sample per process; "
                  f"using 2 (the part encoder normalises over the batch)", file=sys.stderr)
    sampler = torch.utils.data.DistributedSampler(ds, num_replicas=world, rank=rank, shuffle=True, seed=t.seed,
                                                  drop_last=len(ds) >= per_proc * world)
    loader = torch.utils.data.DataLoader(ds, batch_size=per_proc, sampler=sampler, collate_fn=collate,
                                         num_workers=t.num_workers, drop_last=len(ds) >= per_proc * world)
    if len(loader) == 0:
        raise SystemExit(f"drape train: no training batches ({len(ds)} frames, {world} process(es))")
    total = t.steps or t.epochs * len(loader)
    grid = unit_grid(max(1, t.generated_points // cfg.model.generator.num_patches), device=device)

    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[local_rank] if device.type == "cuda" else None)
    if rank == 0:
        n_params = count_parameters(model) - count_parameters(model.codes)
        print(f"drape train: {variant}, preset {cfg.preset}, {len(garments)} garments, {len(ds)} frames, "
              f"{n_params / 1e6:.2f} M parameters (+{count_parameters(model.codes) / 1e6:.2f} M codes), "
              f"{world} process(es) x batch {per_proc}, steps {step} -> {total}", flush=True)

    log_file = None
    writer = None
    if rank == 0:
        new_log = not (out / "log.csv").exists() or resume is None
        log_file = open(out / "log.csv", "w" if new_log else "a", newline="")
        writer = csv.DictWriter(log_file, fieldnames=LOG_FIELDS, extrasaction="ignore")
        if new_log:
            writer.writeheader()
    bar = None
    if rank == 0 and not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=step, desc=f"train {variant}", dynamic_ncols=True)

    model.train()
    acc: dict[str, float] = {}
    n_acc = 0
    t0 = time.time()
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
            f = lr_factor(cfg, step, total)
            for g in optimizer.param_groups:
                g["lr"] = g["initial_lr"] * f
            batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
            out_ = net(batch["cano_verts"], batch["posed_verts"], batch["vtransf"], batch["garment"],
                       batch["point_idx"], grid if model.generator is not None else None)
            loss, logs = total_loss(out_, batch, cfg.loss, step / total)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
            optimizer.step()
            step += 1
            done = bi + 1
            for k, v in logs.items():
                acc[k] = acc.get(k, 0.0) + v
            n_acc += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{logs['loss']:.3g}", cd=f"{logs['cd'] * 1e4:.2f}")
            if rank == 0 and (step % t.log_every == 0 or step == total):
                row = {k: v / n_acc for k, v in acc.items()}
                row.update(step=step, epoch=epoch, lr=optimizer.param_groups[0]["lr"],
                           sec_per_step=(time.time() - t0) / n_acc)
                writer.writerow(row)
                log_file.flush()
                acc, n_acc, t0 = {}, 0, time.time()
            if rank == 0 and step % t.checkpoint_every == 0 and step < stop:
                save_checkpoint(ckpt_path, model, optimizer, step, epoch, cfg, garments, tpl, done)
        else:  # the epoch ran to its end
            epoch, done = epoch + 1, 0
            continue
        break  # total reached inside the epoch
    if rank == 0:
        save_checkpoint(ckpt_path, model, optimizer, step, epoch, cfg, garments, tpl, done)
        log_file.close()
        if bar is not None:
            bar.close()
        print(f"drape train: {'done' if step >= total else 'stopped'}, {step} of {total} steps -> {ckpt_path}",
              flush=True)
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return 0
