"""How much of the loose CD no model of the pose can remove: the skirt's own motion (issue 9).

For each training sequence of a garment, every frame is paired with the frame of the same sequence
(same body, same garment, at least ``--gap`` frames away) whose legs are closest in the body's
normalised frame (root and facing removed: the frame the model sees), and, second, with the one
closest in pose *and* in the legs' velocity (the previous frame's, what ``model.motion`` reads).  For
pairs whose legs match within ``--pose-mm`` (and whose leg velocities match within ``--vel`` m/s),
the other frame's simulated scan, moved into this frame's body frame, is scored as if it were the
answer to this frame, with the metric of ``drape eval`` (:func:`drape.metrics.frame_metrics`, loose CD
in 1e-4 m^2).  That is the error of a perfect lookup of "what this garment looked like when the
body was in this pose": what the swing of the cloth adds on top of the pose.

Two draws of a scattered surface differ by about twice what the best single answer (their mean)
misses by, for squared distances, so half the pair's loose CD estimates the floor of a pose-only
model on these frames.

    .venv/bin/python scripts/swing_floor.py [--data data/synth] [--garments ...] [--pairs 60] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from drape.metrics import frame_metrics, leg_vertex_mask
from drape.normalise import body_frame, body_velocity
from models.cutmap import load_cut_map
from models.data import previous_frames
from models.motion import FPS
from service.bundle import Bundle


def sequence_features(files: list[Path], tpl, legs: np.ndarray, prev: dict) -> list[dict]:
    """Per frame file: its normalised leg vertices (L, 3) and their velocity (L, 3) m/s (None without
    a predecessor)."""
    out = []
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            v = z["body_verts"].astype(np.float32)
        fr = body_frame(v, tpl)
        local = fr.to_local(v)
        vel = None
        if f in prev:
            with np.load(prev[f][0], allow_pickle=False) as z:
                vel = body_velocity(local, z["body_verts"].astype(np.float32), fr, prev[f][1])[legs]
        out.append({"file": f, "legs": local[legs], "vel": vel})
    return out


def best_partners(feats: list[dict], gap: int, pose_m: float, vel_ms: float | None,
                  past: int = 0, past_m: float = 0.0) -> list[tuple[int, int, float, float]]:
    """(i, j, pose distance m, velocity distance m/s) for each frame i with a partner j at least
    ``gap`` frames away whose mean leg-vertex distance is under ``pose_m`` (and, with ``vel_ms``,
    whose mean leg velocity difference is under it; with ``past``, whose legs ``past`` frames before
    were within ``past_m`` too, each in its own frame's normalised frame), the closest in pose such."""
    n = len(feats)
    legs = np.stack([f["legs"] for f in feats])  # (n, L, 3)
    has_vel = np.array([f["vel"] is not None for f in feats])
    vels = np.stack([np.zeros_like(f["legs"]) if f["vel"] is None else f["vel"] for f in feats])  # (n, L, 3), 0 where none
    pairs = []
    for i in range(n):
        d = np.linalg.norm(legs - legs[i], axis=2).mean(1)
        d[max(0, i - gap + 1):i + gap] = np.inf
        if past:
            if i < past:
                continue
            dp = np.full(n, np.inf)
            dp[past:] = np.linalg.norm(legs[:n - past] - legs[i - past], axis=2).mean(1)
            d[dp >= past_m] = np.inf
        if vel_ms is not None:
            if not has_vel[i]:
                continue
            dv = np.where(has_vel, np.linalg.norm(vels - vels[i], axis=2).mean(1), np.inf)
            d[dv >= vel_ms] = np.inf
        else:
            dv = np.full(n, np.nan)
        j = int(np.argmin(d))
        if np.isfinite(d[j]) and d[j] < pose_m:
            pairs.append((i, j, float(d[j]), float(dv[j])))
    return pairs


def score_pair(fa: Path, fb: Path, tpl, cut: np.ndarray) -> dict:
    """frame_metrics of ``fb``'s scan, moved into ``fa``'s body frame, as the answer to ``fa``."""
    with np.load(fa, allow_pickle=False) as za, np.load(fb, allow_pickle=False) as zb:
        va, vb = za["body_verts"], zb["body_verts"]
        fra, frb = body_frame(va, tpl), body_frame(vb, tpl)
        pts = fra.to_world(frb.to_local(zb["scan_pc"])).astype(np.float32)
        nml = fra.dirs_to_world(frb.dirs_to_local(zb["scan_n"])).astype(np.float32)
        pred = {"points": pts, "normals": nml, "labels": np.zeros(len(pts), np.uint8)}
        return frame_metrics(pred, za["scan_pc"], za["scan_n"], tpl.points_on(va), cut)


#: pair kinds: what must match besides the legs now (the velocity: the previous frame's, the history:
#: the legs ``--past`` frames before)
KINDS = ("pose", "pose+velocity", "pose+velocity+history", "pose+history")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="data/synth")
    p.add_argument("--bundle", default="models/bundles/default", help="for its body template only")
    p.add_argument("--garments", nargs="+", default=["floor_dress", "knee_skirt", "short_flared_skirt", "pencil_skirt"])
    p.add_argument("--split", default="train")
    p.add_argument("--gap", type=int, default=15, help="frames between the two of a pair, at least")
    p.add_argument("--pose-mm", type=float, default=10.0, help="mean leg-vertex distance of a pair, at most")
    p.add_argument("--vel", type=float, default=0.1, help="mean leg-velocity difference (m/s) of a motion pair, at most")
    p.add_argument("--past", type=int, default=10, help="frames back of the history pairs' second pose match")
    p.add_argument("--past-mm", type=float, default=20.0, help="mean leg-vertex distance of a history pair then, at most")
    p.add_argument("--pairs", type=int, default=60, help="pairs scored per garment and kind (evenly spaced)")
    p.add_argument("--kinds", nargs="+", default=list(KINDS), choices=list(KINDS),
                   help="pair kinds scored (pose+history: the legs now and --past frames before, what a "
                        "model.motion_lag model reads, without the velocity)")
    p.add_argument("--json", default=None)
    a = p.parse_args()
    tpl = Bundle.load(a.bundle).template
    legs = leg_vertex_mask(tpl.vert_parts)
    data = Path(a.data)
    results = {"args": vars(a), "garments": {}}
    for g in a.garments:
        cut = load_cut_map(data / g / "cut_map.npz", tpl.num_points)
        files = sorted((data / g / a.split).glob("*.npz"))
        prev = previous_frames(files, FPS)
        seqs: dict[str, list[Path]] = defaultdict(list)
        for f in files:
            seqs[f.stem.rpartition(".")[0]].append(f)
        kinds = {k: (a.vel if "velocity" in k else None, a.past if "history" in k else 0) for k in a.kinds}
        found: dict[str, list] = {k: [] for k in kinds}
        for s, fs in tqdm(sorted(seqs.items()), desc=f"{g}: pairs", dynamic_ncols=True):
            feats = sequence_features(fs, tpl, legs, prev)
            for kind, (vel, past) in kinds.items():
                found[kind] += [(fs[i], fs[j], d, dv) for i, j, d, dv in
                                best_partners(feats, a.gap, a.pose_mm / 1e3, vel, past, a.past_mm / 1e3)]
        res = {"frames": len(files)}
        for kind, pairs in found.items():
            pick = pairs[::max(1, len(pairs) // a.pairs)][:a.pairs]
            rows = [score_pair(fa, fb, tpl, cut) for fa, fb, _, _ in tqdm(pick, desc=f"{g}: {kind}", dynamic_ncols=True)]
            lcd = np.array([r["loose_cd"] for r in rows]) * 1e4
            res[kind] = {"pairs_found": len(pairs), "scored": len(rows),
                         "pose_mm": round(float(np.mean([x[2] for x in pick]) * 1e3), 2) if pick else None,
                         "velocity_ms": round(float(np.nanmean([x[3] for x in pick])), 3) if pick and "velocity" in kind else None,
                         "loose_cd_mean": round(float(lcd.mean()), 2) if len(rows) else None,
                         "loose_cd_median": round(float(np.median(lcd)), 2) if len(rows) else None,
                         "floor_estimate": round(float(lcd.mean() / 2), 2) if len(rows) else None}
        results["garments"][g] = res
        print(g, json.dumps(res), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
