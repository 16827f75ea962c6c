"""Training steps per second of ``drape train`` under several settings, measured in one run.

Builds a small synthetic dataset the way the tests do (``models.toy.write_toy_dataset``) but on
the real Anny template (13,718 vertices, 47,911 body points) with 40,000 scan points per frame,
so a step moves the point counts of the real data.  Each setting trains ``--steps`` steps through
the real training loop (``models.train.train``: data loader, autocast, losses, Adam), the settings
interleaved over ``--rounds`` rounds so a machine shared with other jobs slows them alike; the
first ``--warmup`` steps of each run are not counted.  Prints a table and writes ``--json``.

    .venv/bin/python scripts/train_speed.py --steps 12 --rounds 2 --json docs/results/train_speed.json

Settings (on top of ``--preset``, default cpu):

* ``before``  -- the previous cpu preset: fp32, workers 0, torch's default thread count;
* ``bf16``    -- bf16 autocast (AMX), workers 0;
* ``workers`` -- fp32, one loader worker;
* ``after``   -- bf16 autocast, one loader worker, threads = CPUs;
* ``after-1t`` -- the same with one torch thread (a machine whose other core is busy).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SETTINGS = {
    "before": ["train.autocast=off", "train.num_workers=0"],
    "bf16": ["train.autocast=bf16", "train.num_workers=0"],
    "workers": ["train.autocast=off", "train.num_workers=1"],
    "after": ["train.autocast=bf16", "train.num_workers=1"],
    "after-1t": ["train.autocast=bf16", "train.num_workers=1", "train.threads=1"],
    "fp32-1t": ["train.autocast=off", "train.num_workers=1", "train.threads=1"],
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--steps", type=int, default=12, help="steps per run")
    p.add_argument("--warmup", type=int, default=2, help="first steps of each run not counted")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    p.add_argument("--frames", type=int, default=8, help="training frames per garment")
    p.add_argument("--json", help="write the figures here")
    p.add_argument("--keep", help="build the dataset and runs here (default: a temporary folder)")
    args = p.parse_args(argv)

    import torch

    from drape.template import BodyTemplate
    from models import train as train_mod
    from models.config import preset
    from models.precompute import load_or_compute
    from models.toy import write_toy_dataset

    default_threads = torch.get_num_threads()
    work = Path(args.keep or tempfile.mkdtemp(prefix="train_speed_"))
    tpl = BodyTemplate.load(REPO / "models" / "assets" / "anny_default.npz")
    data = write_toy_dataset(work / "data", garments=("skirt", "dress"), frames=args.frames, test_frames=1,
                             scan_points=40000, template=tpl)
    tables = work / "tables.npz"
    load_or_compute(tpl, preset(args.preset).model, tables)  # once, shared by every run

    def one(name: str, r: int) -> list[float]:
        out = work / f"{name}.{r}"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        shutil.copy(tables, out / "tables.npz")
        extra = [x for kv in SETTINGS[name] for x in ("--set", kv)]
        if name == "before":
            extra += ["--threads", str(default_threads)]
        parser = argparse.ArgumentParser()
        train_mod.add_arguments(parser)
        a = parser.parse_args(["--preset", args.preset, "--data", str(data), "--out", str(out), "--quiet",
                               "--steps", str(args.steps), "--device", "cpu", "--set", "train.eval_every=0",
                               *extra])
        if train_mod.run(a) != 0:
            raise SystemExit(f"train_speed: {name} failed")
        rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
        return [x["sec"] for x in rows if x.get("kind") == "train" and x["step"] > args.warmup]

    secs: dict[str, list[float]] = {n: [] for n in args.settings}
    t0 = time.time()
    for r in range(args.rounds):
        for name in args.settings:
            secs[name] += one(name, r)
            print(f"round {r} {name}: median {statistics.median(secs[name]):.3f} s/step", flush=True)
    cfg = preset(args.preset)
    res = {"preset": args.preset, "steps_per_run": args.steps, "warmup": args.warmup, "rounds": args.rounds,
           "batch": cfg.train.batch_size, "body_points": cfg.train.body_points, "gt_points": cfg.train.gt_points,
           "generated_points": cfg.train.generated_points, "torch_default_threads": default_threads,
           "torch": torch.__version__, "seconds": round(time.time() - t0, 1), "settings": {}}
    print(f"\n{'setting':>8} {'s/step median':>14} {'s/step min':>11} {'steps/s':>8}  ({len(secs[args.settings[0]])}"
          f" steps each, preset {args.preset}, batch {cfg.train.batch_size})")
    for name, v in secs.items():
        med = statistics.median(v)
        res["settings"][name] = {"set": SETTINGS[name], "sec_per_step_median": round(med, 4),
                                 "sec_per_step_min": round(min(v), 4), "steps_per_sec": round(1 / med, 4),
                                 "steps": len(v)}
        print(f"{name:>8} {med:14.3f} {min(v):11.3f} {1 / med:8.3f}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
