"""Training: a loss that falls, checkpoints that round-trip and resume, DDP with 2 CPU processes."""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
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
    cfg = json.loads((run / "config.json").read_text())["config"]["train"]
    assert cfg["variant"] == "no-cutmap" and cfg["garments"] == ["skirt"]  # the run's config says what it trained
    # the same choice through the one config mechanism (--set), and a wrong one named
    run2 = tmp_path / "do"
    assert train_cli(data, run2, "--steps", "1", "--set", "train.variant=deform-only",
                     "--set", "train.garments=('skirt',)") == 0
    _, meta2 = train_mod.load_run(run2)
    assert meta2["variant"] == "deform-only" and [g["name"] for g in meta2["garments"]] == ["skirt"]
    with pytest.raises(SystemExit, match="train.variant must be one of"):
        train_cli(data, tmp_path / "bad", "--steps", "1", "--set", "train.variant=tight")


# ------------------------------------------------------------------- cheaper steps, schedule, logs


def test_subsampled_points_and_full_generator_output(data):
    cfg = preset("smoke")
    ds = FrameDataset(data, "train", variant="hybrid", gt_points=300, body_points=200)
    s = ds[0]
    assert s["scan_pc"].shape == s["scan_n"].shape == (300, 3)
    assert s["point_idx"].shape == (200,) and len(np.unique(s["point_idx"])) == 200  # without replacement
    assert (ds.garments[s["garment"]].labels[s["point_idx"]] != 2).all()  # hybrid: never region 2
    assert not np.array_equal(s["point_idx"], ds[1]["point_idx"])  # a fresh subset per item
    batch = collate([ds[0], ds[4]])
    assert batch["scan_pc"].shape == (2, 300, 3) and batch["point_idx"].shape == (2, 200)
    model = train_mod.build_model(cfg, ds.tpl, ds.garments, "hybrid")
    out = model(batch["cano_verts"], batch["posed_verts"], batch["vtransf"], batch["garment"],
                batch["point_idx"], unit_grid(16))
    assert out["body_points"].shape == out["body_normals"].shape == (2, 200, 3)
    assert out["gen_points"].shape == (2, 8 * 16, 3)  # every generated point reaches the loss


def test_plan_sampling_trains_the_generator_on_its_plans(data, tmp_path):
    """train.plan_sampling: each garment's plan has train.generated_points points, the batch's
    generated points come from its garments' plans (those points exactly), and a CLI run with the
    plans rebuilt mid-run trains and logs finite losses."""
    cfg = preset("smoke")
    cfg.train.generated_points = 128
    ds = FrameDataset(data, "train", variant="hybrid", gt_points=300, body_points=200)
    model = train_mod.build_model(cfg, ds.tpl, ds.garments, "hybrid")
    names = [g.name for g in ds.garments]
    plans = train_mod.training_plans(model, data, ds.tpl, names, cfg, torch.device("cpu"), frames=2)
    assert set(plans["plans"]) == set(range(len(names)))
    for q, qp, keep in plans["plans"].values():
        assert len(keep) == 128 and q.shape[0] == len(qp) and int(keep.max()) < q.shape[0] * q.shape[1]
    batch = collate([ds[0], ds[len(ds) - 1]])
    pts, nrm = train_mod.plan_generator_outputs(model, batch, plans)
    assert pts.shape == nrm.shape == (2, 128, 3)
    model.eval()
    with torch.no_grad():  # sample 0's points are its garment's plan decoded for it alone
        gi = int(batch["garment"][0])
        q, qp, keep = plans["plans"][gi]
        one, _ = model.generator.forward_plan(batch["cano_verts"][:1], batch["posed_verts"][:1],
                                              model.codes(batch["garment"][:1])[0], plans["stats"], q, qp)
        again, _ = train_mod.plan_generator_outputs(model, batch, plans)
    assert float((one[0, keep] - again[0]).abs().max()) < 1e-5
    run = tmp_path / "plan"
    assert train_cli(data, run, "--steps", "3", "--set", "train.plan_sampling=True", "--set", "train.plan_every=2",
                     "--set", "train.generated_points=128") == 0
    rows = [json.loads(l) for l in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1, 2, 3]
    assert all(np.isfinite(r["loss"]) for r in rows if r["kind"] == "train")


def test_bf16_autocast_step_is_finite(data):
    cfg = preset("smoke")
    cfg.train.autocast = "bf16"
    ds = FrameDataset(data, "train", variant="hybrid", gt_points=512, body_points=256)
    torch.manual_seed(0)
    model = train_mod.build_model(cfg, ds.tpl, ds.garments, "hybrid")
    opt = train_mod.make_optimizer(model, cfg)
    batch = collate([ds[0], ds[4]])
    dev = train_mod.resolve_device("cpu")
    with train_mod.autocast(cfg, dev):
        code = model.pose_encoder(batch["cano_verts"], batch["posed_verts"])
        out = model(batch["cano_verts"], batch["posed_verts"], batch["vtransf"], batch["garment"],
                    batch["point_idx"], unit_grid(16))
    assert code.dtype == torch.bfloat16  # autocast is on: the MLPs ran in bf16
    assert out["gen_points"].dtype == torch.float32  # the generator's xyz layer stays fp32
    out = {k: v.float() for k, v in out.items()}
    loss, logs = total_loss(out, batch, cfg.loss, progress=0.5)
    opt.zero_grad()
    loss.backward()
    assert torch.isfinite(loss) and all(np.isfinite(v) for v in logs.values()), logs
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
    opt.step()
    assert all(torch.isfinite(p).all() for p in model.parameters())
    cfg.train.autocast = "off"
    assert not isinstance(train_mod.autocast(cfg, dev), torch.autocast)


def test_schedule_is_step_based():
    cfg = preset("cpu")
    total = cfg.train.steps
    start = cfg.loss.nml_start
    assert 0 < start < 1 and cfg.loss.nml_pre_factor == 0.0
    w = [train_mod.schedule(cfg, s, total)["w_nml"] for s in range(total)]
    first_on = next(i for i, x in enumerate(w) if x > 0)
    assert first_on == int(np.ceil(start * total)) and all(x == 0 for x in w[:first_on])
    assert all(x == cfg.loss.w_nml for x in w[first_on:])
    lr = np.array([train_mod.schedule(cfg, s, total)["lr_factor"] for s in range(total)])
    warm = int(round(cfg.train.lr_warmup * total))
    assert warm > 0 and lr[0] < 0.05 and np.all(np.diff(lr[:warm + 1]) > 0) and lr[warm] == pytest.approx(1.0)
    assert np.all(np.diff(lr[warm:]) <= 1e-12) and lr[-1] == pytest.approx(cfg.train.lr_final_fraction, abs=1e-4)
    cfg.train.lr_schedule, cfg.train.lr_warmup = "step", 0.0
    cfg.train.lr_step_at, cfg.train.lr_step_gamma = (0.5, 0.75), 0.1
    got = [train_mod.lr_factor(cfg, s, 100) for s in (0, 49, 50, 74, 75, 99)]
    assert got == pytest.approx([1, 1, 0.1, 0.1, 0.01, 0.01])
    # the paper preset keeps the reference: normals from 40 % on, x1e-6 before
    p = preset("paper")
    assert train_mod.schedule(p, 39, 100)["w_nml"] == pytest.approx(1e-6)
    assert train_mod.schedule(p, 40, 100)["w_nml"] == 1.0


def test_loss_log_held_out_cd_and_plot(data, tmp_path):
    run = tmp_path / "log"
    assert train_cli(data, run, "--steps", "4", "--set", "train.eval_every=2", "--set", "train.eval_frames=2") == 0
    rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    tr = [r for r in rows if r["kind"] == "train"]
    ev = [r for r in rows if r["kind"] == "eval"]
    assert [r["step"] for r in tr] == [1, 2, 3, 4]
    for r in tr:
        assert {"loss", "cd", "m2s", "s2m", "nml", "reg", "latent", "collision", "lr", "w_nml", "sec"} <= set(r)
        assert np.isfinite(r["loss"]) and r["sec"] > 0
    assert [r["step"] for r in ev] == [2, 4]
    assert all(r["frames"] == 2 and np.isfinite(r["cd"]) and r["cd"] > 0 for r in ev)
    png = tmp_path / "curves.png"
    p = argparse.ArgumentParser()
    train_mod.add_arguments(p)
    assert train_mod.run(p.parse_args(["--plot", "--out", str(run), "--png", str(png)])) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_resume_continues_the_step_count_and_the_log(data, tmp_path):
    run = tmp_path / "r"
    assert train_cli(data, run, "--steps", "6", "--stop-after", "2") == 0
    # an interrupted run logged past its last checkpoint: those lines are dropped on resume
    with open(run / "log.jsonl", "a") as f:
        f.write(json.dumps({"kind": "train", "step": 3, "loss": 1.0}) + "\n" + '{"kind": "tra')
    assert train_cli(data, run, "--resume", "--stop-after", "2") == 0
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 4
    assert train_cli(data, run, "--resume") == 0
    steps = [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]
    full, small = run / "checkpoint.pt", run / "weights.pt"
    assert small.stat().st_size < 0.6 * full.stat().st_size
    w = torch.load(small, weights_only=True)
    assert "optimizer" not in w and w["step"] == 6
    assert all(v.dtype == torch.float32 for v in w["model"].values() if v.is_floating_point())
    # the weights alone (what gets committed) rebuild the same model and resume the count
    copy = tmp_path / "from_weights"
    copy.mkdir()
    for f in ("weights.pt", "template.npz"):
        shutil.copy(run / f, copy / f)
    a, _ = train_mod.load_run(run)
    b, meta = train_mod.load_run(copy)
    for k, v in a.state_dict().items():
        assert torch.equal(b.state_dict()[k], v), k
    assert train_cli(data, copy, "--resume", "--steps", "8") == 0
    assert torch.load(copy / "checkpoint.pt", weights_only=True)["step"] == 8


def test_loader_workers_do_not_change_the_batches(data, tmp_path):
    a, b = tmp_path / "w0", tmp_path / "w1"
    assert train_cli(data, a, "--steps", "3") == 0
    assert train_cli(data, b, "--steps", "3", "--set", "train.num_workers=1") == 0
    wa = torch.load(a / "weights.pt", weights_only=True)["model"]
    wb = torch.load(b / "weights.pt", weights_only=True)["model"]
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], atol=1e-6, rtol=1e-5, msg=k)


def test_device_and_threads_plumbing(monkeypatch):
    assert train_mod.resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        assert train_mod.resolve_device(None) == torch.device("cpu")
        with pytest.raises(SystemExit, match="no CUDA"):
            train_mod.resolve_device("cuda")
    else:
        assert train_mod.resolve_device("cuda", local_rank=0) == torch.device("cuda:0")
    with pytest.raises(SystemExit):
        train_mod.resolve_device("tpu")
    cfg = preset("cpu")
    assert cfg.train.num_workers == 1
    cfg.train.autocast = "bf16"
    ctx = train_mod.autocast(cfg, torch.device("cpu"))
    assert isinstance(ctx, torch.autocast) and ctx.fast_dtype == torch.bfloat16 and ctx.device == "cpu"
    cpus = len(os.sched_getaffinity(0))
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert train_mod.cpu_threads(cfg) == cpus
    assert train_mod.cpu_threads(cfg, requested=3) == 3
    monkeypatch.setenv("LOCAL_WORLD_SIZE", str(2 * cpus))
    assert train_mod.cpu_threads(cfg) == 1
    cfg.train.threads = 5
    assert train_mod.cpu_threads(cfg) == 5
