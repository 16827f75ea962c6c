"""A narrower generator (or pose encoder) taught by a trained one: ``drape distill``.

The served frame's longer thread is the generator's (docs/PERFORMANCE.md): its patch decoders
(2 -> widths -> 6 per point, 8 patches) are most of its multiply-adds.  Training a narrower model
from the scans takes the hours the teacher took; matching the teacher does not.  Every generated
point has its twin in the teacher's output (the same patch and UV point), so the student learns
by regression, point by point, on the training poses:

- the student's patch decoders start as the teacher's, **pruned**: per layer the channels whose
  activations, times their outgoing weights, carry the most (summed over the patches and some
  training frames; the same channels in every patch, since the two patches of a leg part share
  their AdaIN rows), and in each squeeze-excite the hidden units with the largest weights;
- the part encoder is the teacher's and stays frozen (both generators read the same style); the
  AdaIN MLP and the patch decoders train, in eval form (BatchNorm at its running statistics: the
  function that is exported is the one that is trained);
- each sample's grid is the one its garment serves (``--generated``: the bundle's per-patch
  counts), since the instance norms' statistics depend on it;
- loss: ``1e4 * mean |p_s - p_t|^2 + w_normal * mean(1 - n_s . n_t)`` over every generated point.

The pose encoder, the shape decoder and the garment codes are copied unchanged.

``--pose-hidden F`` distils the pose encoder instead (the calling thread's longest stage once the
generator was narrowed, docs/PERFORMANCE.md round 19): every hidden layer of its PointNet++ MLPs
keeps ``F`` of its channels (the highest mean |activation| x outgoing-weight norm on training
frames), the last layer of each MLP (the level's output, read by the next level and the feature
propagation, and the pose code itself) keeps its width, and the student regresses the teacher's
pose code at every vertex (``mean (c_s - c_t)^2 / var(c_t)``), its BatchNorms in training form
(the fine-tune on the scans that follows trains them so too); the generator, the shape decoder and
the codes are the teacher's.  The output is a
run folder like ``drape train``'s (``checkpoint.pt``, ``weights.pt``, ``config.json`` with the
student's widths, the teacher's ``log.jsonl``) that ``drape export`` reads, plus
``distill.json`` / ``distill_log.jsonl`` (the teacher, the widths, the error curve on held-out
frames) and ``distill_state.pt`` (optimiser and step, for ``--resume``).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from .config import to_dict
from .data import FrameDataset, Garment, collate
from .networks import Dense, Generator, PatchDecoder, PoseEncoder, adain, count_parameters, unit_grid

DISTILL_STATE = "distill_state.pt"
POINT_SCALE = 1e4  # m^2 -> cm^2, the unit of the training CD


def parse_widths(text: str) -> tuple[int, ...]:
    """``"64,32,32"`` -> (64, 32, 32)."""
    try:
        w = tuple(int(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise ValueError(f"widths must be comma-separated positive integers, got {text!r}") from None
    if not w or min(w) < 1:
        raise ValueError(f"widths must be comma-separated positive integers, got {text!r}")
    return w


# ------------------------------------------------------------------------------------------ pruning


@torch.no_grad()
def layer_activations(gen: Generator, params: torch.Tensor, grid: torch.Tensor) -> list[list[torch.Tensor]]:
    """Every patch's hidden activations: [patch][layer] (B, M, C_l) after the ReLU.

    params: (B, 4, 2 * sum(widths)) the AdaIN parameters (:meth:`Generator._params`); grid (M, 2)."""
    B = params.shape[0]
    g = grid[None].expand(B, -1, -1)
    out = []
    for i, p in enumerate(gen.patches):
        x, off, acts = g, 0, []
        prm = params[:, i // gen.per_part]
        for lin, bn, se, w in zip(p.linears, p.bns, p.ses, p.widths):
            mean, std = prm[:, off:off + w], prm[:, off + w:off + 2 * w]
            off += 2 * w
            x = torch.relu(se(bn(adain(lin(x), mean, std))))
            acts.append(x)
        out.append(acts)
    return out


@torch.no_grad()
def channel_scores(gen: Generator, params: torch.Tensor, grid: torch.Tensor) -> list[torch.Tensor]:
    """Per hidden layer (C_l,): the summed, over patches, mean |activation| times the norm of the
    channel's outgoing weights (what removing it would take from the next layer's input)."""
    acts = layer_activations(gen, params, grid)
    L = len(gen.patches[0].widths)
    scores = []
    for l in range(L):
        s = 0.0
        for p, a in zip(gen.patches, acts):
            nxt = p.linears[l + 1].weight if l + 1 < L else p.out.weight  # (C_out, C_l)
            s = s + a[l].abs().mean((0, 1)) * nxt.norm(dim=0)
        scores.append(s)
    return scores


def _top(score: torch.Tensor, k: int) -> torch.Tensor:
    """The indices of the ``k`` largest scores, in increasing index order (int64)."""
    return torch.sort(torch.topk(score, k).indices).values


@torch.no_grad()
def prune_generator(gen: Generator, widths: tuple[int, ...], params: torch.Tensor, grid: torch.Tensor,
                    se_reduction: int) -> Generator:
    """A copy of ``gen`` with ``widths`` hidden channels per layer (each at most the teacher's),
    keeping the highest :func:`channel_scores`; with the teacher's widths it is the teacher.

    params (B, 4, 2 * sum(teacher widths)), grid (M, 2): the frames the scores are taken on."""
    tw = tuple(gen.patches[0].widths)
    if len(widths) != len(tw) or any(w > t for w, t in zip(widths, tw)):
        raise ValueError(f"student widths must have {len(tw)} layers, each at most the teacher's {tw}, got {widths}")
    scores = channel_scores(gen, params, grid)
    keep = [_top(s, w) for s, w in zip(scores, widths)]
    student = copy.deepcopy(gen)
    # the AdaIN rows: per layer [mean (C_l), std (C_l)] at the teacher's offsets
    rows, off = [], 0
    for k, t in zip(keep, tw):
        rows += [off + k, off + t + k]
        off += 2 * t
    rows = torch.cat(rows)
    old = gen.adain_mlp[2]
    new = torch.nn.Linear(old.in_features, len(rows)).to(old.weight)
    new.weight.copy_(old.weight[rows])
    new.bias.copy_(old.bias[rows])
    student.adain_mlp[2] = new
    patches = []
    for p in gen.patches:
        q = PatchDecoder(widths, se_reduction).to(old.weight)
        prev = None  # the kept input channels of the layer (None: the 2 grid coordinates)
        for l, k in enumerate(keep):
            w = p.linears[l].weight[k]
            q.linears[l].weight.copy_(w if prev is None else w[:, prev])
            q.linears[l].bias.copy_(p.linears[l].bias[k])
            for name in ("weight", "bias", "running_mean", "running_var"):
                getattr(q.bns[l], name).copy_(getattr(p.bns[l], name)[k])
            q.bns[l].num_batches_tracked.copy_(p.bns[l].num_batches_tracked)
            fc1, fc2 = p.ses[l].fc1.weight[:, k], p.ses[l].fc2.weight[k]  # (h, C'), (C', h)
            h = q.ses[l].fc1.weight.shape[0]
            hid = _top(fc1.norm(dim=1) * fc2.norm(dim=0), h)
            q.ses[l].fc1.weight.copy_(fc1[hid])
            q.ses[l].fc2.weight.copy_(fc2[:, hid])
            prev = k
        q.out.weight.copy_(p.out.weight[:, prev])
        q.out.bias.copy_(p.out.bias)
        patches.append(q)
    student.patches = torch.nn.ModuleList(patches)
    return student


def pose_hidden_widths(pose_cfg, fraction: float):
    """(sa_mlps, fp_mlps) of a pose encoder whose hidden layers keep ``fraction`` of the teacher's
    channels (at least 8, at most all); each MLP's last width (the level's output) unchanged."""
    if not 0 < fraction <= 1:
        raise ValueError(f"the pose encoder's hidden fraction must be in (0, 1], got {fraction}")

    def cut(mlp):
        return tuple([max(8, min(w, int(round(w * fraction)))) for w in mlp[:-1]] + [mlp[-1]])
    return tuple(cut(m) for m in pose_cfg.sa_mlps), tuple(cut(m) for m in pose_cfg.fp_mlps)


def _mlps(enc: PoseEncoder) -> list:
    return list(enc.sa) + list(enc.fp)


@torch.no_grad()
def pose_channel_scores(enc: PoseEncoder, cano: torch.Tensor, posed: torch.Tensor) -> list[list[torch.Tensor]]:
    """Per MLP of ``enc`` (its SA levels, then its FP levels), per hidden layer (all but the last):
    (C,) mean |activation| (after BatchNorm and ReLU, in eval form) times the norm of the next layer's
    weights on that channel, on the bodies ``cano``, ``posed`` (B, V, 3)."""
    acts: dict[int, torch.Tensor] = {}
    hooks = []
    for seq in _mlps(enc):
        for layer in list(seq)[:-1]:
            def hook(mod, _inp, out, key=id(layer)):
                a = out.detach().abs().reshape(-1, out.shape[-1]).mean(0)
                acts[key] = a if key not in acts else acts[key] + a
            hooks.append(layer.register_forward_hook(hook))
    was = enc.training
    enc.eval()
    try:
        enc(cano, posed)
    finally:
        enc.train(was)
        for h in hooks:
            h.remove()
    out = []
    for seq in _mlps(enc):
        layers = list(seq)
        out.append([acts[id(a)] * b.linear.weight.norm(dim=0) for a, b in zip(layers[:-1], layers[1:])])
    return out


@torch.no_grad()
def prune_pose_encoder(enc: PoseEncoder, student: PoseEncoder, cano: torch.Tensor, posed: torch.Tensor) -> PoseEncoder:
    """Fill ``student`` (a pose encoder built with narrower hidden widths: each MLP's last width the
    teacher's, every width at most the teacher's, the same grouping tables) from the teacher ``enc``:
    its hidden layers the teacher's channels of the highest :func:`pose_channel_scores` on the bodies
    ``cano``, ``posed`` (B, V, 3), every other weight copied; with the teacher's widths it is the
    teacher.  Returns ``student``."""
    teacher_mlps = [tuple(l.linear.out_features for l in seq) for seq in _mlps(enc)]
    want = [tuple(l.linear.out_features for l in seq) for seq in _mlps(student)]
    if len(want) != len(teacher_mlps) or any(
            len(w) != len(t) or w[-1] != t[-1] or any(a > b for a, b in zip(w, t)) for w, t in zip(want, teacher_mlps)):
        raise ValueError(f"the student's pose MLPs must keep the teacher's layers and last widths, each width at most "
                         f"the teacher's {teacher_mlps}, got {want}")
    student.load_state_dict({k: v for k, v in enc.state_dict().items() if not k.startswith(("sa.", "fp."))},
                            strict=False)
    scores = pose_channel_scores(enc, cano, posed)
    for t_seq, s_seq, sc, w in zip(_mlps(enc), _mlps(student), scores, want):
        prev = None  # the kept input channels (None: all of the level's inputs)
        for j, (tl, sl) in enumerate(zip(t_seq, s_seq)):
            keep = _top(sc[j], w[j]) if j < len(w) - 1 else None
            wt = tl.linear.weight if keep is None else tl.linear.weight[keep]
            sl.linear.weight.copy_(wt if prev is None else wt[:, prev])
            if tl.linear.bias is not None:
                sl.linear.bias.copy_(tl.linear.bias if keep is None else tl.linear.bias[keep])
            for name in ("weight", "bias", "running_mean", "running_var"):
                v = getattr(tl.bn, name)
                getattr(sl.bn, name).copy_(v if keep is None else v[keep])
            sl.bn.num_batches_tracked.copy_(tl.bn.num_batches_tracked)
            prev = keep
    return student


def pose_distill_loss(cs: torch.Tensor, ct: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """The student's pose code ``cs`` against the teacher's ``ct``, both (B, V, C): mean squared error
    over the teacher code's variance (1 = no better than its mean).  Returns (loss, logs: loss, rel_rms)."""
    loss = ((cs - ct) ** 2).mean() / ct.var().clamp_min(1e-12)
    return loss, {"loss": float(loss.detach()), "rel_rms": float(loss.detach().sqrt())}


# ------------------------------------------------------------------------------------------ training


def distill_loss(ps: torch.Tensor, ns: torch.Tensor, pt: torch.Tensor, nt: torch.Tensor,
                 w_normal: float) -> tuple[torch.Tensor, dict[str, float]]:
    """Point-by-point regression of the student's (ps, ns) on the teacher's (pt, nt), all (B, N, 3).

    Returns (loss, logs: loss, rms_mm, normal_deg)."""
    d2 = ((ps - pt) ** 2).sum(-1)
    cos = (ns * nt).sum(-1).clamp(-1.0, 1.0)
    loss = POINT_SCALE * d2.mean() + w_normal * (1.0 - cos).mean()
    with torch.no_grad():
        logs = {"loss": float(loss), "rms_mm": float(d2.mean().sqrt() * 1e3),
                "normal_deg": float(torch.rad2deg(torch.arccos(cos)).mean())}
    return loss, logs


class Pair:
    """Teacher and student generators over one frozen part encoder.

    ``run(batch, grid)`` -> (student points, normals), (teacher points, normals), each (B, K*M, 3)."""

    def __init__(self, teacher: Generator, student: Generator):
        self.teacher = teacher.eval().requires_grad_(False)
        self.student = student.eval()
        self.student.part_encoder = self.teacher.part_encoder  # shared and frozen
        self.student.part_encoder.requires_grad_(False)

    def trainable(self) -> list[torch.nn.Parameter]:
        return list(self.student.adain_mlp.parameters()) + list(self.student.patches.parameters())

    def run(self, posed: torch.Tensor, code: torch.Tensor, grid: torch.Tensor):
        with torch.no_grad():
            style = self.teacher.style(posed, code)  # the student's too: one part encoder
            t = self.teacher.grid_points(self.teacher.adain_mlp(style), grid)
        s = self.student.grid_points(self.student.adain_mlp(style), grid)
        return s, t


class PosePair:
    """Teacher and student pose encoders: ``run(cano, posed)`` -> (student code, teacher code) (B, V, C).
    The teacher in eval form and frozen; the student trains in training form (BatchNorm on the batch),
    as the whole model does in the fine-tune after."""

    def __init__(self, teacher: PoseEncoder, student: PoseEncoder):
        self.teacher = teacher.eval().requires_grad_(False)
        self.student = student.train()

    def trainable(self) -> list[torch.nn.Parameter]:
        return list(self.student.parameters())

    def run(self, cano: torch.Tensor, posed: torch.Tensor):
        with torch.no_grad():
            t = self.teacher(cano, posed)
        return self.student(cano, posed), t


@torch.no_grad()
def pose_heldout_error(pair: PosePair, test: FrameDataset, idx: list[int]) -> dict[str, float]:
    """The pose code's error on held-out frames, the student in eval form (as exported): rel_rms over
    the teacher code's spread."""
    pair.student.eval()
    try:
        losses = []
        for i in idx:
            s = collate([test[i]])
            cs, ct = pair.run(s["cano_verts"], s["posed_verts"])
            losses.append(pose_distill_loss(cs, ct)[1]["loss"])
    finally:
        pair.student.train()
    return {"rel_rms": float(np.sqrt(np.mean(losses)))}


def garment_grids(garments: list[dict], generated: dict[str, int], K: int) -> dict[int, torch.Tensor]:
    """Garment index -> its served patch grid (M, 2): ``generated`` overrides a garment's count, as
    ``drape export --generated`` does (:func:`export.onnx_export.with_generated`, whose ValueError
    names an unknown garment or a count that is not a positive multiple of the K patches)."""
    from export.onnx_export import with_generated

    served, _ = with_generated(garments, generated, K)
    return {i: unit_grid(int(g["num_generated"]) // K) for i, g in enumerate(served)}


def garment_batches(ds: FrameDataset, batch: int, rng: np.random.Generator):
    """Endless batches of indices of one garment each, garments in proportion to their frames."""
    by_g: dict[int, list[int]] = {}
    for i, (gi, _) in enumerate(ds.items):
        by_g.setdefault(gi, []).append(i)
    keys = sorted(by_g)
    weights = np.array([len(by_g[k]) for k in keys], float)
    weights /= weights.sum()
    while True:
        gi = keys[rng.choice(len(keys), p=weights)]
        yield rng.choice(by_g[gi], size=min(batch, len(by_g[gi])), replace=False).tolist()


def _lr(step: int, total: int, base: float, warmup: float = 0.02, final: float = 0.05) -> float:
    w = max(1, int(total * warmup))
    if step < w:
        return float(base * (step + 1) / w)
    t = (step - w) / max(1, total - w)
    return float(base * (final + (1 - final) * 0.5 * (1 + np.cos(np.pi * min(1.0, t)))))


@torch.no_grad()
def heldout_error(pair: Pair, test: FrameDataset, idx: list[int], code_of, grids) -> dict[str, float]:
    """The distillation error on held-out frames (the same ones at every call)."""
    rms, deg = [], []
    for i in idx:
        s = collate([test[i]])
        gi = int(s["garment"][0])
        (ps, ns), (pt, nt) = pair.run(s["posed_verts"], code_of(s["garment"]), grids[gi])
        _, logs = distill_loss(ps, ns, pt, nt, 0.0)
        rms.append(logs["rms_mm"] ** 2)
        deg.append(logs["normal_deg"])
    return {"rms_mm": float(np.sqrt(np.mean(rms))), "normal_deg": float(np.mean(deg))}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--teacher", required=True, help="the trained run folder (drape train --out)")
    p.add_argument("--data", required=True, help="the dataset the teacher was trained on")
    p.add_argument("--out", required=True, help="the student's run folder")
    p.add_argument("--widths", default=None, help="the student's patch-decoder widths, e.g. 64,32,32")
    p.add_argument("--pose-hidden", type=float, default=None, metavar="F",
                   help="distil the pose encoder instead: its hidden layers keep this fraction of their channels")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=4, help="frames per step (one garment per step)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--w-normal", type=float, default=0.1, help="weight of the normals' 1 - cos term")
    p.add_argument("--generated", nargs="*", default=None, metavar="GARMENT=N",
                   help="each garment's served generated count (as drape export --generated)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: all)")
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--eval-frames", type=int, default=8)
    p.add_argument("--checkpoint-every", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue the student in --out")
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    from export.onnx_export import parse_generated

    from .train import WEIGHTS, build_model, load_run, save_checkpoint

    out, teacher_dir = Path(args.out), Path(args.teacher)
    if (args.widths is None) == (args.pose_hidden is None):
        print("drape distill: give one of --widths (the generator) and --pose-hidden (the pose encoder)",
              file=sys.stderr)
        return 2
    pose = args.pose_hidden is not None
    try:
        widths = None if pose else parse_widths(args.widths)
    except ValueError as e:
        print(f"drape distill: --widths: {e}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    teacher, ckpt = load_run(teacher_dir)
    if teacher.generator is None and not pose:
        print(f"drape distill: {teacher_dir} is a {teacher.variant} run: it has no generator", file=sys.stderr)
        return 2
    cfg, tpl = ckpt["cfg"], ckpt["template"]
    tw = tuple(cfg.model.generator.widths)
    scfg = copy.deepcopy(cfg)
    if pose:
        try:
            sa_mlps, fp_mlps = pose_hidden_widths(cfg.model.pose, args.pose_hidden)
        except ValueError as e:
            print(f"drape distill: --pose-hidden: {e}", file=sys.stderr)
            return 2
        scfg.model.pose = dataclasses.replace(cfg.model.pose, sa_mlps=sa_mlps, fp_mlps=fp_mlps)
    elif len(widths) != len(tw) or any(w > t for w, t in zip(widths, tw)):
        print(f"drape distill: --widths must have {len(tw)} layers, each at most the teacher's {tw}, got {widths}",
              file=sys.stderr)
        return 2
    else:
        scfg.model.generator = dataclasses.replace(cfg.model.generator, widths=widths)
    part = "pose_encoder." if pose else "generator."
    labels = ckpt["model"]["cut_labels"].numpy()
    garments = [Garment(g["name"], int(g["num_generated"]), labels[i], g.get("meta", {}))
                for i, g in enumerate(ckpt["garments"])]
    state_path = out / DISTILL_STATE
    resume = args.resume and state_path.exists()
    if not resume and (out / WEIGHTS).exists():
        print(f"drape distill: {out} holds a run; pass --resume to continue it or choose another --out",
              file=sys.stderr)
        return 2
    names = [g["name"] for g in ckpt["garments"]]
    K = cfg.model.generator.num_patches
    try:
        grids = garment_grids(ckpt["garments"], parse_generated(args.generated), K)
    except ValueError as e:
        print(f"drape distill: {e}", file=sys.stderr)
        return 2
    ds = FrameDataset(args.data, "train", tpl, names, variant=teacher.variant, flip_prob=cfg.train.flip_prob,
                      gt_points=1, body_points=1, seed=args.seed)
    test = FrameDataset(args.data, "test", tpl, names, variant=teacher.variant, gt_points=1, body_points=1)
    test_idx = np.linspace(0, len(test) - 1, max(1, args.eval_frames)).round().astype(int).tolist()
    codes = teacher.codes.global_codes.detach()

    def code_of(garment: torch.Tensor) -> torch.Tensor:
        return codes[garment]

    student_model = build_model(scfg, tpl, garments, teacher.variant, tables=None,
                                cache=teacher_dir / "tables.npz")
    sd = {k: v for k, v in teacher.state_dict().items() if not k.startswith(part)}
    missing, _ = student_model.load_state_dict(sd, strict=False)
    if any(not k.startswith(part) for k in missing):
        raise RuntimeError(f"drape distill: the student lacks {[k for k in missing if not k.startswith(part)]}")
    rng = np.random.default_rng(args.seed)
    if resume:
        st = torch.load(state_path, map_location="cpu", weights_only=True)
        student_model.load_state_dict(torch.load(out / "checkpoint.pt", map_location="cpu",
                                                 weights_only=True)["model"])
        step = int(st["step"])
        rng.bit_generator.state = json.loads(st["rng"])
    else:
        # prune on a few training frames of every garment, at the garment's served grid
        picks = np.linspace(0, len(ds) - 1, 16).round().astype(int)
        samples = collate([ds[int(i)] for i in picks])
        if pose:
            prune_pose_encoder(teacher.pose_encoder, student_model.pose_encoder, samples["cano_verts"],
                               samples["posed_verts"])
        else:
            params = teacher.generator._params(samples["posed_verts"], code_of(samples["garment"]), None)
            student_model.generator = prune_generator(teacher.generator, widths, params, grids[0],
                                                      cfg.model.generator.se_reduction)
        step = 0
        out.mkdir(parents=True, exist_ok=True)
        for f in ("template.npz", "tables.npz", "log.jsonl", "training.png"):
            if (teacher_dir / f).exists():
                shutil.copy2(teacher_dir / f, out / f)
    if pose:
        pair = PosePair(teacher.pose_encoder, student_model.pose_encoder)
    else:
        pair = Pair(teacher.generator, student_model.generator)
    opt = torch.optim.Adam(pair.trainable(), lr=args.lr)
    if resume:
        opt.load_state_dict(st["optimizer"])
    (out / "config.json").write_text(json.dumps(
        {"config": to_dict(scfg), "variant": teacher.variant, "garments": [g.to_json() for g in garments]}, indent=1))
    info = {"teacher": str(teacher_dir), "teacher_step": int(ckpt["step"]),
            "part": "pose_encoder" if pose else "generator"}
    if pose:
        info.update({"pose_hidden": args.pose_hidden,
                     "teacher_pose": {"sa_mlps": [list(m) for m in cfg.model.pose.sa_mlps],
                                      "fp_mlps": [list(m) for m in cfg.model.pose.fp_mlps]},
                     "pose": {"sa_mlps": [list(m) for m in sa_mlps], "fp_mlps": [list(m) for m in fp_mlps]},
                     "steps": args.steps, "batch": args.batch, "lr": args.lr,
                     "teacher_pose_parameters": count_parameters(teacher.pose_encoder),
                     "student_pose_parameters": count_parameters(pair.student)})
    else:
        info.update({"teacher_widths": list(cfg.model.generator.widths), "widths": list(widths), "steps": args.steps,
                     "batch": args.batch, "lr": args.lr, "w_normal": args.w_normal,
                     "generated": {g["name"]: int(len(grids[i]) * K) for i, g in enumerate(ckpt["garments"])},
                     "teacher_generator_parameters": count_parameters(teacher.generator),
                     "student_generator_parameters": count_parameters(pair.student)})
    log = open(out / "distill_log.jsonl", "a" if resume else "w")
    def evaluate() -> dict:
        return (pose_heldout_error(pair, test, test_idx) if pose else
                heldout_error(pair, test, test_idx, code_of, grids))

    if not resume:
        e = evaluate()
        log.write(json.dumps({"kind": "eval", "step": 0, **e}) + "\n")
        log.flush()
        if not args.quiet and pose:
            print(f"drape distill: pose encoder pruned to {info['pose']}: held-out pose code "
                  f"{e['rel_rms']:.3f} of its spread, rms", flush=True)
        elif not args.quiet:
            print(f"drape distill: pruned {info['teacher_widths']} -> {list(widths)}: held-out "
                  f"{e['rms_mm']:.2f} mm rms, normals {e['normal_deg']:.2f} deg", flush=True)
    batches = garment_batches(ds, args.batch, rng)
    for _ in range(step):  # the same batches as an unbroken run
        next(batches)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=args.steps, initial=step, desc="distill", dynamic_ncols=True)

    def save():
        # the model's own step stays the teacher's (the scans it was trained on); the distillation's
        # step lives in distill_state.pt and distill.json
        save_checkpoint(out / "checkpoint.pt", student_model, opt, int(ckpt["step"]), int(ckpt["epoch"]), scfg,
                        garments, tpl, int(ckpt.get("batch_in_epoch", 0)))
        torch.save({"step": step, "optimizer": opt.state_dict(), "rng": json.dumps(rng.bit_generator.state)},
                   state_path.with_suffix(".tmp"))
        state_path.with_suffix(".tmp").replace(state_path)
        (out / "distill.json").write_text(json.dumps({**info, "done_steps": step}, indent=1) + "\n")

    t_step = time.time()
    while step < args.steps:
        idx = next(batches)
        s = collate([ds[i] for i in idx])
        gi = int(s["garment"][0])
        for g in opt.param_groups:
            g["lr"] = _lr(step, args.steps, args.lr)
        if pose:
            cs, ct = pair.run(s["cano_verts"], s["posed_verts"])
            loss, logs = pose_distill_loss(cs, ct)
        else:
            (ps, ns), (pt, nt) = pair.run(s["posed_verts"], code_of(s["garment"]), grids[gi])
            loss, logs = distill_loss(ps, ns, pt, nt, args.w_normal)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        now = time.time()
        log.write(json.dumps({"kind": "train", "step": step, "garment": names[gi], **logs,
                              "lr": opt.param_groups[0]["lr"], "sec": round(now - t_step, 4)}) + "\n")
        t_step = now
        if bar is not None:
            bar.update(1)
            bar.set_postfix({"rel_rms": f"{logs['rel_rms']:.3f}"} if pose else
                            {"rms_mm": f"{logs['rms_mm']:.2f}", "deg": f"{logs['normal_deg']:.1f}"})
        if step % args.eval_every == 0 or step == args.steps:
            e = evaluate()
            log.write(json.dumps({"kind": "eval", "step": step, **e}) + "\n")
            t_step = time.time()
        if step % args.checkpoint_every == 0 or step == args.steps:
            log.flush()
            save()
    log.close()
    if bar is not None:
        bar.close()
    save()
    what = "pose" if pose else "generator"  # the parameter counts' keys in info
    print(f"drape distill: {step} steps -> {out} ({info['part'].replace('_', ' ')} "
          f"{info[f'teacher_{what}_parameters']} -> {info[f'student_{what}_parameters']} parameters)", flush=True)
    return 0
