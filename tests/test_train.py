"""Training: a loss that falls, checkpoints that round-trip and resume, DDP with 2 CPU processes."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from models import train as train_mod
from models.config import preset
from models.data import FrameDataset, collate, list_garments, load_garment
from models.losses import total_loss
from models.networks import unit_grid
from models.toy import write_toy_dataset

REPO = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("toy") / "data", frames=4, test_frames=1)


def train_cli(data, out, *extra):
    import argparse

    p = argparse.ArgumentParser()
    train_mod.add_arguments(p)
    return train_mod.run(p.parse_args(["--preset", "smoke", "--data", str(data), "--out", str(out), "--quiet",
                                       "--threads", "1", *extra]))


@pytest.mark.parametrize("variant", ["hybrid", "deform-only"])
def test_loss_falls_on_a_fixed_batch(data, variant):
    cfg = preset("smoke")
    ds = FrameDataset(data, "train", variant=variant, gt_points=512, body_points=256)
    tpl = ds.tpl
    torch.manual_seed(0)
    model = train_mod.build_model(cfg, tpl, ds.garments, variant)
    opt = train_mod.make_optimizer(model, cfg)
    batch = collate([ds[0], ds[4]])
    grid = unit_grid(16) if model.generator is not None else None
    losses = []
    for _ in range(25):
        out = model(batch["cano_verts"], batch["posed_verts"], batch["vtransf"], batch["garment"],
                    batch["point_idx"], grid)
        loss, _ = total_loss(out, batch, cfg.loss, progress=0.0)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.85 * np.mean(losses[:3]), losses


def test_optimizer_groups_follow_the_reference():
    cfg = preset("paper")
    assert (cfg.train.lr_deformer, cfg.train.lr_generator, cfg.train.lr_codes) == (3e-4, 5e-4, 5e-4)
    assert cfg.train.grad_clip == 0.1
    assert (cfg.loss.w_cd, cfg.loss.w_nml, cfg.loss.w_reg, cfg.loss.w_latent, cfg.loss.w_collision) == \
        (1e4, 1.0, 2e3, 1.0, 2e-2)


def test_checkpoint_round_trip_and_resume(data, tmp_path):
    run = tmp_path / "run"
    assert train_cli(data, run, "--steps", "4") == 0  # 8 frames, batch 2: one epoch
    for f in ("checkpoint.pt", "template.npz", "tables.npz", "config.json", "log.csv"):
        assert (run / f).exists(), f
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 4 and ckpt["config"]["preset"] == "smoke"
    assert [g["name"] for g in ckpt["garments"]] == list_garments(data)
    assert ckpt["template_id"] == "toy"

    model, meta = train_mod.load_run(run)
    assert meta["cfg"] == train_mod.from_dict(ckpt["config"]) and not model.training
    for k, v in ckpt["model"].items():
        assert torch.equal(model.state_dict()[k], v), k
    # the loaded model reproduces a fresh one given the same weights
    ds = FrameDataset(data, "test", meta["template"])
    s = collate([ds[0]])
    again, _ = train_mod.load_run(run)
    a = model(s["cano_verts"], s["posed_verts"], s["vtransf"], s["garment"], None, unit_grid(8))
    b = again(s["cano_verts"], s["posed_verts"], s["vtransf"], s["garment"], None, unit_grid(8))
    for k in a:
        assert torch.equal(a[k], b[k])

    # refuses to overwrite, resumes on request, and an interrupted run = one straight through
    assert train_cli(data, run, "--steps", "8") == 2
    run = tmp_path / "interrupted"
    assert train_cli(data, run, "--steps", "8", "--stop-after", "4") == 0
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 4
    assert train_cli(data, run, "--resume") == 0
    straight = tmp_path / "straight"
    assert train_cli(data, straight, "--steps", "8") == 0
    r = torch.load(run / "checkpoint.pt", weights_only=True)
    s8 = torch.load(straight / "checkpoint.pt", weights_only=True)
    assert r["step"] == s8["step"] == 8
    for k in s8["model"]:
        torch.testing.assert_close(r["model"][k], s8["model"][k], atol=1e-6, rtol=1e-5, msg=k)
    with open(run / "log.csv") as f:
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert steps == list(range(1, 9))


def test_resume_inside_an_epoch(data, tmp_path):
    run, straight = tmp_path / "mid", tmp_path / "straight"
    assert train_cli(data, run, "--steps", "6", "--stop-after", "3") == 0  # inside the first epoch
    ck = torch.load(run / "checkpoint.pt", weights_only=True)
    assert (ck["step"], ck["epoch"], ck["batch_in_epoch"]) == (3, 0, 3)
    assert train_cli(data, run, "--resume") == 0
    assert train_cli(data, straight, "--steps", "6") == 0
    a = torch.load(run / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(straight / "checkpoint.pt", weights_only=True)["model"]
    for k in b:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=1e-5, msg=k)


def test_ddp_two_processes(data, tmp_path):
    """The same command under torchrun: 2 CPU processes on gloo, a few steps."""
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "drape.cli", "train", "--preset", "smoke", "--data", str(data), "--out", str(out),
           "--steps", "3", "--set", "train.batch_size=4", "--quiet", "--threads", "1"]
    res = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "2 process(es) x batch 2" in res.stdout
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ck["step"] == 3
    model, _ = train_mod.load_run(out)
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_train_cli_variants_and_garment_subset(data, tmp_path):
    run = tmp_path / "nc"
    assert train_cli(data, run, "--steps", "2", "--variant", "no-cutmap", "--garments", "skirt") == 0
    model, meta = train_mod.load_run(run)
    assert meta["variant"] == "no-cutmap" and model.num_garments == 1
    np.testing.assert_array_equal(model.cut_labels[0].numpy(), load_garment(data, "skirt", meta["template"]).labels)
