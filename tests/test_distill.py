"""``drape distill``: pruning keeps the teacher when nothing is pruned, and the student learns the
teacher's points on a real (smoke) run, then loads and exports like any run."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.testing import make_smoke_run, random_generator  # noqa: E402
from models import distill  # noqa: E402
from models.networks import unit_grid  # noqa: E402


def _params(gen, tpl, B=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    posed = torch.from_numpy(np.asarray(tpl.verts, np.float32))[None].repeat(B, 1, 1)
    posed = posed + 0.02 * torch.randn(posed.shape, generator=g)
    code = 0.1 * torch.randn(B, gen.adain_mlp[0].in_features - gen.part_encoder.style_dim, generator=g)
    return posed, code, gen._params(posed, code, None)


def test_prune_to_the_same_widths_is_the_teacher():
    gen, _, tpl, cfg = random_generator()
    posed, code, params = _params(gen, tpl)
    grid = unit_grid(64)
    student = distill.prune_generator(gen, tuple(gen.patches[0].widths), params, grid,
                                      cfg.generator.se_reduction).eval()
    with torch.no_grad():
        a = gen(posed, posed, code, grid)
        b = student(posed, posed, code, grid)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-6)


def test_prune_keeps_the_strongest_channels_and_checks_widths():
    gen, _, tpl, cfg = random_generator()
    _, _, params = _params(gen, tpl)
    grid = unit_grid(64)
    scores = distill.channel_scores(gen, params, grid)
    w = tuple(max(1, t // 2) for t in gen.patches[0].widths)
    student = distill.prune_generator(gen, w, params, grid, cfg.generator.se_reduction)
    keep0 = torch.sort(torch.topk(scores[0], w[0]).indices).values
    torch.testing.assert_close(student.patches[0].linears[0].weight, gen.patches[0].linears[0].weight[keep0])
    assert student.adain_mlp[2].out_features == 2 * sum(w)
    assert tuple(student.patches[3].widths) == w
    with pytest.raises(ValueError, match="at most the teacher"):
        distill.prune_generator(gen, tuple(t + 1 for t in gen.patches[0].widths), params, grid, 4)
    with pytest.raises(ValueError, match="comma-separated"):
        distill.parse_widths("64,x")


def test_loss_is_zero_on_the_teacher_and_counts_every_point():
    p = torch.randn(2, 50, 3)
    n = torch.nn.functional.normalize(torch.randn(2, 50, 3), dim=-1)
    loss, logs = distill.distill_loss(p, n, p.clone(), n.clone(), 0.1)
    assert float(loss) < 1e-6 and logs["rms_mm"] < 1e-3
    q = p.clone()
    q[1, 49] += torch.tensor([0.01, 0.0, 0.0])  # one point 1 cm off
    _, logs = distill.distill_loss(q, n, p, n, 0.0)
    assert logs["rms_mm"] == pytest.approx(10.0 / np.sqrt(100), rel=1e-4)


def _args(**kw):
    p = argparse.ArgumentParser()
    distill.add_arguments(p)
    argv = []
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}"] + ([] if v is True else [str(v)])
    return p.parse_args(argv)


def test_distill_run_learns_resumes_and_exports(tmp_path):
    from export.onnx_export import export_bundle
    from models.train import load_run

    data, run = make_smoke_run(tmp_path, train_steps=2)
    out = tmp_path / "student"
    teacher, _ = load_run(run)
    tw = tuple(teacher.generator.patches[0].widths)
    w = ",".join(str(max(1, t // 2)) for t in tw)
    common = dict(teacher=run, data=data, out=out, widths=w, batch=2, lr=3e-3, threads=1, eval_every=20,
                  eval_frames=2, checkpoint_every=10, quiet=True)
    bad = dict(common, widths=",".join(str(t + 1) for t in tw))
    assert distill.run(_args(steps=1, **bad)) == 2  # wider than the teacher: a message, not a traceback
    assert distill.run(_args(steps=1, **dict(common, widths="8,x"))) == 2
    assert distill.run(_args(steps=1, generated="nosuch=64", **common)) == 2  # as drape export --generated
    assert distill.run(_args(steps=1, generated="skirt=3", **common)) == 2  # not a multiple of the patches
    assert not out.exists()
    assert distill.run(_args(steps=20, **common)) == 0
    assert distill.run(_args(steps=20, **common)) == 2  # a run is there: --resume or another --out
    assert distill.run(_args(steps=40, resume=True, **common)) == 0
    rows = [json.loads(line) for line in (out / "distill_log.jsonl").read_text().splitlines()]
    evals = [r for r in rows if r["kind"] == "eval"]
    assert [r["step"] for r in evals] == [0, 20, 40]
    assert evals[-1]["rms_mm"] < 0.8 * evals[0]["rms_mm"]  # the student moved towards the teacher
    assert [r["step"] for r in rows if r["kind"] == "train"] == list(range(1, 41))
    info = json.loads((out / "distill.json").read_text())
    assert info["done_steps"] == 40 and info["widths"] == [int(x) for x in w.split(",")]
    student, ckpt = load_run(out)
    assert tuple(student.generator.patches[0].widths) == tuple(info["widths"])
    assert ckpt["cfg"].model.generator.widths == tuple(info["widths"])
    # everything but the generator's patch decoders and AdaIN MLP is the teacher's
    ts, ss = teacher.state_dict(), student.state_dict()
    for k, v in ts.items():
        if not (k.startswith("generator.patches.") or k.startswith("generator.adain_mlp.")):
            torch.testing.assert_close(ss[k], v, rtol=0, atol=0)
    # the scans' own loss continues from there (drape train --resume; the distillation's Adam is not its)
    from models import train as train_mod

    p = argparse.ArgumentParser()
    train_mod.add_arguments(p)
    assert train_mod.run(p.parse_args(["--data", str(data), "--out", str(out), "--resume", "--quiet",
                                       "--threads", "1", "--steps", str(ckpt["step"] + 1)])) == 0
    tuned, ck2 = load_run(out)
    assert ck2["step"] == ckpt["step"] + 1 and tuple(tuned.generator.patches[0].widths) == tuple(info["widths"])
    bundle = export_bundle(out, tmp_path / "bundle", data=data, int8=False, name="student", frames=1, examples=1,
                           exporter="torchscript", threads=1, timing_runs=1, log=lambda msg: None)
    man = json.loads((tmp_path / "bundle" / "manifest.json").read_text())
    assert man["parity"]["passed"], man["parity"]
    assert bundle is not None


def test_pose_hidden_widths_keep_each_level_output():
    from models.config import realtime

    sa, fp = distill.pose_hidden_widths(realtime().model.pose, 0.5)
    assert sa == ((16, 16, 64), (32, 32, 128), (64, 64, 128), (64, 64, 256))
    assert fp == ((64, 128), (64, 128), (64, 64), (32, 32))
    with pytest.raises(ValueError, match=r"in \(0, 1\]"):
        distill.pose_hidden_widths(realtime().model.pose, 0.0)


def test_pose_distill_prunes_learns_and_exports(tmp_path):
    """--pose-hidden: pruned to the teacher's own widths the pose encoder is the teacher's; on a real
    (smoke) run the student's pose code moves towards the teacher's, everything but the pose encoder
    stays the teacher's, and the run resumes, trains on the scans and exports with parity."""
    import dataclasses

    from export.onnx_export import export_bundle
    from models.data import Garment
    from models.train import build_model, load_run

    data, run = make_smoke_run(tmp_path, train_steps=2)
    teacher, ck = load_run(run)
    labels = ck["model"]["cut_labels"].numpy()
    garments = [Garment(g["name"], int(g["num_generated"]), labels[i], g.get("meta", {}))
                for i, g in enumerate(ck["garments"])]
    same = build_model(ck["cfg"], ck["template"], garments, teacher.variant, tables=None, cache=run / "tables.npz")
    g = torch.Generator().manual_seed(0)
    cano = torch.from_numpy(np.asarray(ck["template"].verts, np.float32))[None].repeat(2, 1, 1)
    posed = cano + 0.02 * torch.randn(cano.shape, generator=g)
    distill.prune_pose_encoder(teacher.pose_encoder, same.pose_encoder, cano, posed)
    with torch.no_grad():
        torch.testing.assert_close(same.pose_encoder.eval()(cano, posed), teacher.pose_encoder.eval()(cano, posed),
                                   rtol=0, atol=1e-6)
    wider = dataclasses.replace(ck["cfg"].model.pose, sa_mlps=tuple((m[0] + 1,) + tuple(m[1:])
                                                                    for m in ck["cfg"].model.pose.sa_mlps))
    cfg2 = __import__("copy").deepcopy(ck["cfg"])
    cfg2.model.pose = wider
    bad = build_model(cfg2, ck["template"], garments, teacher.variant, tables=None, cache=run / "tables.npz")
    with pytest.raises(ValueError, match="at most"):
        distill.prune_pose_encoder(teacher.pose_encoder, bad.pose_encoder, cano, posed)

    out = tmp_path / "pose_student"
    common = dict(teacher=run, data=data, out=out, batch=2, lr=3e-3, threads=1, eval_every=20, eval_frames=2,
                  checkpoint_every=10, quiet=True)
    assert distill.run(_args(steps=1, **common)) == 2  # neither --widths nor --pose-hidden
    assert distill.run(_args(steps=1, widths="8,8", pose_hidden=0.5, **common)) == 2  # both
    assert distill.run(_args(steps=1, pose_hidden=1.5, **common)) == 2
    assert not out.exists()
    assert distill.run(_args(steps=20, pose_hidden=0.5, **common)) == 0
    assert distill.run(_args(steps=30, pose_hidden=0.5, resume=True, **common)) == 0
    rows = [json.loads(line) for line in (out / "distill_log.jsonl").read_text().splitlines()]
    evals = [r for r in rows if r["kind"] == "eval"]
    assert [r["step"] for r in evals] == [0, 20, 30] and all(np.isfinite(r["rel_rms"]) for r in evals)
    # the student trains in training form (BatchNorm on the batch); the 2-step teacher's running
    # statistics are still near their start, so its eval form is no target to score here
    train = [r["rel_rms"] for r in rows if r["kind"] == "train"]
    assert np.mean(train[-5:]) < 0.8 * np.mean(train[:5])
    info = json.loads((out / "distill.json").read_text())
    assert info["part"] == "pose_encoder" and info["done_steps"] == 30
    student, ckpt = load_run(out)
    assert [list(m) for m in ckpt["cfg"].model.pose.sa_mlps] == info["pose"]["sa_mlps"]
    assert student.pose_encoder.code_dim == teacher.pose_encoder.code_dim
    ts, ss = teacher.state_dict(), student.state_dict()
    for k, v in ts.items():
        if not k.startswith("pose_encoder."):
            torch.testing.assert_close(ss[k], v, rtol=0, atol=0)
    from models import train as train_mod

    p = argparse.ArgumentParser()
    train_mod.add_arguments(p)
    assert train_mod.run(p.parse_args(["--data", str(data), "--out", str(out), "--resume", "--quiet",
                                       "--threads", "1", "--steps", str(ckpt["step"] + 1)])) == 0
    export_bundle(out, tmp_path / "bundle", data=data, int8=False, name="pose_student", frames=1, examples=1,
                  exporter="torchscript", threads=1, timing_runs=1, log=lambda msg: None)
    man = json.loads((tmp_path / "bundle" / "manifest.json").read_text())
    assert man["parity"]["passed"], man["parity"]
    assert man["training"]["model"]["pose"]["sa_mlps"] == info["pose"]["sa_mlps"]
