"""A complete, real bundle for tests, in seconds: :func:`make_smoke_bundle`.

The smoke preset's model on the toy template (``models/toy.py``: about 1700 vertices, 2000 body
points), trained for a couple of steps on a tiny toy dataset and exported by the real exporter
(parity, checks, int8 variant, manifest, verification by the service's loader).  It uses the
``torchscript`` exporter because the dynamo one takes about a minute here for the three graphs;
``tests/test_export.py`` covers the dynamo path.  The first call in a process builds the bundle
(about 10 s); later calls with the same arguments copy it.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import io
import shutil
import tempfile
from pathlib import Path

_CACHE: dict[tuple, Path] = {}
_CACHE_ROOT: Path | None = None


def _cache_root() -> Path:
    global _CACHE_ROOT
    if _CACHE_ROOT is None:
        _CACHE_ROOT = Path(tempfile.mkdtemp(prefix="drape-smoke-bundles-"))
        atexit.register(shutil.rmtree, _CACHE_ROOT, ignore_errors=True)
    return _CACHE_ROOT


def make_smoke_run(folder: Path, *, train_steps: int = 2, garments=("skirt", "dress"), variant: str = "hybrid",
                   seed: int = 0, sets: tuple[str, ...] = ()) -> tuple[Path, Path]:
    """A toy dataset and a smoke-preset run trained for ``train_steps`` steps; returns (data, run).

    ``sets``: config overrides as ``drape train --set`` takes them (``model.decoder.width=16``)."""
    import torch

    from models import train as train_mod
    from models.toy import write_toy_dataset

    folder = Path(folder)
    data = write_toy_dataset(folder / "data", garments=tuple(garments), frames=1, test_frames=1, seed=seed)
    run = folder / "run"
    p = argparse.ArgumentParser()
    train_mod.add_arguments(p)
    n = torch.get_num_threads()
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            rc = train_mod.run(p.parse_args(["--preset", "smoke", "--data", str(data), "--out", str(run), "--quiet",
                                             "--threads", "1", "--steps", str(max(1, train_steps)),
                                             "--variant", variant, "--seed", str(seed)]
                                            + [a for kv in sets for a in ("--set", kv)]))
    finally:
        torch.set_num_threads(n)
    if rc != 0:
        raise RuntimeError(f"smoke training failed ({rc})")
    return data, run


def make_smoke_bundle(tmp_path: Path, *, train_steps: int = 2, int8: bool = True, fp16: bool = False,
                      exporter: str = "torchscript", garments=("skirt", "dress"), variant: str = "hybrid",
                      name: str = "smoke", cache: bool = True, sets: tuple[str, ...] = (),
                      even: bool = False) -> Path:
    """Build (or copy from this process's cache) a smoke bundle at ``tmp_path / name``; returns it.

    Args:
        tmp_path: a folder of the caller's (pytest's ``tmp_path``).
        train_steps: optimiser steps on the toy data (>= 1).
        int8, fp16: variants to include (fp16 is left out, and said so in the manifest, if it
            cannot be checked here).
        exporter: "torchscript" (fast) or "dynamo".
        garments: toy garments (models/toy.py GARMENTS).
        variant: the model variant (hybrid, deform-only, no-cutmap).
        cache: reuse a bundle built earlier in this process with the same arguments.
        sets: config overrides of the smoke preset (:func:`make_smoke_run`).
        even: the generator on sampling plans (``drape export --even-sampling``).
    """
    import torch

    from .onnx_export import export_bundle

    tmp_path = Path(tmp_path)
    dest = tmp_path / name
    key = (train_steps, int8, fp16, exporter, tuple(garments), variant, tuple(sets), even)
    if not (cache and key in _CACHE):
        work = Path(tempfile.mkdtemp(prefix="smoke-", dir=_cache_root()))
        data, run = make_smoke_run(work, train_steps=train_steps, garments=garments, variant=variant, sets=sets)
        n = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            export_bundle(run, work / "bundle", data=data, int8=int8, fp16=fp16, name=name, frames=2, examples=2,
                          exporter=exporter, threads=1, timing_runs=2, even=even, log=lambda msg: None)
        finally:
            torch.set_num_threads(n)
        _CACHE[key] = work / "bundle"
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(_CACHE[key], dest)
    return dest


def random_generator(seed: int = 0):
    """A smoke-preset generator with random weights and non-trivial BatchNorm statistics (as after
    training), on the toy template: (Generator in eval mode, its FusedGenerator, template, model config)."""
    import torch

    from models.config import preset
    from models.networks import Generator
    from models.precompute import compute_tables
    from models.toy import make_toy_template

    from .graphs import FusedGenerator

    torch.manual_seed(seed)
    cfg = preset("smoke").model
    tpl = make_toy_template()
    gen = Generator(cfg, compute_tables(tpl, cfg))
    for m in gen.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    gen.eval()
    return gen, FusedGenerator(gen).eval(), tpl, cfg
