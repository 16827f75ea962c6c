"""The hybrid FreeCloth model: pose encoder, garment codes, shape decoder, part encoder, generator.

Three exportable modules with plain tensor inputs and outputs (one ONNX graph each):

1. :class:`PoseEncoder`  ``(cano_verts, posed_verts) -> pose_code``
2. :class:`ShapeDecoder` ``(pose_code, cano_verts, posed_verts, vtransf, code_global, code_local)
   -> points, normals`` over all template body points
3. :class:`Generator`    ``(cano_verts, posed_verts, code_global, grid) -> points, normals``

Every sampling / grouping index is a template table from :mod:`models.precompute`, registered as
a buffer, so ``forward`` is gathers, MLPs and arithmetic only (deterministic, no data-dependent
control flow, no weights assigned in forward).  Per-point MLPs are ``nn.Linear`` on (B, N, C)
tensors, each optionally followed by BatchNorm (foldable: :func:`fold_batchnorm_`).  Softplus is
written as ``relu(x) + log1p(exp(-|x|))`` (same values; exports to fast element-wise ops).

:class:`DrapeModel` ties them together with the garment codes for training and evaluation.

Where the paper and the released code differ, the code is followed (noted inline).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .config import GeneratorConfig, ModelConfig, PartEncoderConfig, PoseEncoderConfig, Variant
from .ops import batch_gather, gather, interpolate

NUM_LEG_PARTS = 4

# ------------------------------------------------------------------------------------ building blocks


def softplus(x: torch.Tensor) -> torch.Tensor:
    """Softplus (beta 1) as ``relu(x) + log1p(exp(-|x|))``: exact, overflow-free, exports to
    Relu/Abs/Neg/Exp/Log1p-style ops instead of ONNX Runtime's slow Softplus kernel."""
    return torch.relu(x) + torch.log1p(torch.exp(-torch.abs(x)))


def _exporting() -> bool:
    return bool(torch.compiler.is_exporting() or torch.onnx.is_in_onnx_export() or torch.jit.is_tracing()
                or torch.jit.is_scripting())


def _softplus_auto(x: torch.Tensor) -> torch.Tensor:
    """The fused kernel in eager PyTorch (training: ~3x faster forward + backward on CPU), the
    arithmetic form of :func:`softplus` whenever the graph is being traced or exported."""
    return softplus(x) if _exporting() else F.softplus(x)


class BatchNormLast(nn.BatchNorm1d):
    """BatchNorm1d over the last axis of (..., C) (statistics over all leading axes)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        return super().forward(x.reshape(-1, shape[-1])).reshape(shape)


_ACTS = {"relu": torch.relu, "softplus": _softplus_auto, "none": None}


class Dense(nn.Module):
    """Linear -> optional BatchNorm -> optional activation, on (..., C_in) -> (..., C_out)."""

    def __init__(self, c_in: int, c_out: int, *, bias: bool = True, bn: bool = True, act: str = "relu"):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out, bias=bias)
        self.bn = BatchNormLast(c_out) if bn else nn.Identity()
        self.act_name = act
        self._act = _ACTS[act]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.bn(self.linear(x))
        return self._act(x) if self._act is not None else x


def shared_mlp(c_in: int, widths: Sequence[int], *, bias: bool = False, act: str = "relu") -> nn.Sequential:
    """PointNet shared MLP: Dense(bias=False) + BN + ReLU per layer (the reference's Conv2d stack)."""
    layers, c = [], c_in
    for w in widths:
        layers.append(Dense(c, w, bias=bias, bn=True, act=act))
        c = w
    return nn.Sequential(*layers)


@torch.no_grad()
def fold_batchnorm_(module: nn.Module) -> nn.Module:
    """Fold every eval-mode BatchNorm that directly follows a Linear in a :class:`Dense` into it.

    In place; returns ``module``.  The generator's BatchNorms sit after AdaIN and are left alone.
    Call on a model in ``eval()`` mode: outputs are unchanged up to float rounding.
    """
    for m in module.modules():
        if isinstance(m, Dense) and isinstance(m.bn, nn.BatchNorm1d):
            bn, lin = m.bn, m.linear
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            new = nn.Linear(lin.in_features, lin.out_features, bias=True).to(lin.weight)
            new.weight.copy_(lin.weight * scale[:, None])
            b = lin.bias if lin.bias is not None else torch.zeros_like(bn.running_mean)
            new.bias.copy_((b - bn.running_mean) * scale + bn.bias)
            m.linear, m.bn = new, nn.Identity()
    return module


class SqueezeExcite(nn.Module):
    """SE layer on (B, N, C): x * sigmoid(W2 relu(W1 mean_N(x))), no biases (reference SELayer)."""

    def __init__(self, c: int, reduction: int = 16):
        super().__init__()
        h = max(c // reduction, 1)
        self.fc1 = nn.Linear(c, h, bias=False)
        self.fc2 = nn.Linear(h, c, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = torch.sigmoid(self.fc2(torch.relu(self.fc1(x.mean(1)))))
        return x * s[:, None, :]


def adain(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """Adaptive instance norm written as arithmetic (exports as ReduceMean/Sub/Mul/Sqrt).

    Args:
        x: (B, M, C) features of the M grid points of one patch.
        mean, std: (B, C) style parameters (used directly as the affine bias and weight, as the
            reference's ``assign_adain_params`` does).
    Returns:
        (B, M, C).
    """
    mu = x.mean(1, keepdim=True)
    xc = x - mu
    var = (xc * xc).mean(1, keepdim=True)
    return xc * torch.rsqrt(var + eps) * std[:, None, :] + mean[:, None, :]


def unit_grid(n: int, device=None) -> torch.Tensor:
    """A regular grid of ``n`` points on [-1, 1]^2 (one patch's UV input).

    Powers of two give the reference's ``2^floor(log2 n / 2) x 2^ceil(log2 n / 2)`` lattice;
    other counts a ``round(sqrt n) x ceil(n / rows)`` lattice truncated to ``n`` points.

    Returns:
        (n, 2) float32.
    """
    if n < 1:
        raise ValueError(f"unit_grid: need n >= 1, got {n}")
    if n & (n - 1) == 0:
        rows = 2 ** int(math.floor(math.log2(n) / 2))
    else:
        rows = max(int(round(math.sqrt(n))), 1)
    cols = int(math.ceil(n / rows))
    u = torch.linspace(-1.0, 1.0, rows, device=device) if rows > 1 else torch.zeros(1, device=device)
    v = torch.linspace(-1.0, 1.0, cols, device=device) if cols > 1 else torch.zeros(1, device=device)
    g = torch.stack(torch.meshgrid(u, v, indexing="ij"), -1).reshape(-1, 2)
    return g[:n].contiguous()


def _unit(v: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Normalise (..., 3) vectors (exportable: no F.normalize clamp_min quirks)."""
    return v * torch.rsqrt((v * v).sum(-1, keepdim=True) + eps)


def _triangle_normals(corners: torch.Tensor) -> torch.Tensor:
    """(..., 3 corners, 3) -> (..., 3) unit face normals (right-hand rule)."""
    a, b, c = corners[..., 0, :], corners[..., 1, :], corners[..., 2, :]
    return _unit(torch.cross(b - a, c - a, dim=-1))


def _buffers(module: nn.Module, tables: dict, names: Sequence[str], prefix: str = "") -> None:
    """Register template tables as buffers (named in ``module.table_buffers``: they are rebuilt
    from the template, so a weights-only checkpoint may leave them out, :func:`table_buffer_keys`)."""
    if "table_buffers" not in module.__dict__:
        module.table_buffers = []
    for n in names:
        a = np.asarray(tables[prefix + n])
        t = torch.as_tensor(a, dtype=torch.long if a.dtype.kind in "iu" else torch.float32)
        module.register_buffer(n, t)
        module.table_buffers.append(n)


def table_buffer_keys(model: nn.Module) -> set[str]:
    """State-dict keys of the template-table buffers of ``model`` (derived data, not weights)."""
    return {f"{name}.{b}" if name else b for name, m in model.named_modules()
            for b in m.__dict__.get("table_buffers", ())}


# ------------------------------------------------------------------------------------ (1) pose encoder


def scale_velocity(v: torch.Tensor, scale: float) -> torch.Tensor:
    """``model.motion_scale`` applied to a velocity input (..., 3); at 1.0 the tensor itself, so an
    unscaled model's exported graph has no multiply."""
    return v if scale == 1.0 else v * scale


class PoseEncoder(nn.Module):
    """Ed: PointNet++ (4 SA + 4 FP levels) giving a pose code per template vertex.

    Grouping follows the template's canonical vertices (tables ``pose_*``); relative xyz features
    use the given ``cano_verts`` (the body's own rest shape), as the reference does with
    ``use_xyz=True``.  Every MLP layer is Linear(bias=False) + BN + ReLU (reference Conv2d/1d).

    forward(cano_verts, posed_verts, vertex_idx=None, velocity=None):
        cano_verts: (B, V, 3) float32 rest-pose vertices of the body (template frame).
        posed_verts: (B, V, 3) float32 posed vertices, normalised (:func:`drape.normalise.body_frame`).
        velocity: (B, V, 3) float32 m/s, with ``motion`` only (None: zeros, a still pose).
        returns pose_code: (B, V, C) float32, C = ``cfg.code_dim`` (128 in the paper).

    ``motion``: the per-vertex input is cat(cano, posed, velocity) (9 channels, the velocity last).
    """

    def __init__(self, cfg: PoseEncoderConfig, tables: dict, motion: bool = False, motion_scale: float = 1.0):
        super().__init__()
        self.motion = motion
        self.motion_scale = float(motion_scale)
        self.levels = len(cfg.sa_points)
        for l in range(self.levels):
            _buffers(self, tables, [f"sa{l}_vidx", f"sa{l}_nbr", f"sa{l}_nbr_vidx", f"fp{l}_idx", f"fp{l}_w"],
                     prefix="pose_")
        c, widths = 9 if motion else 6, []
        self.sa = nn.ModuleList()
        for mlp in cfg.sa_mlps:
            self.sa.append(shared_mlp(c + 3, mlp))
            widths.append(c)
            c = mlp[-1]
        widths.append(c)  # widths[l] = channels of level l-1 (widths[0] = 6 input channels)
        self.fp = nn.ModuleList()
        coarse = c
        for i, mlp in enumerate(cfg.fp_mlps):  # coarse -> fine: level L-1 -> level -1
            fine = widths[self.levels - 1 - i]
            self.fp.append(shared_mlp(coarse + fine, mlp))
            coarse = mlp[-1]
        self.code_dim = coarse

    def forward(self, cano_verts: torch.Tensor, posed_verts: torch.Tensor,
                vertex_idx: torch.Tensor | None = None, velocity: torch.Tensor | None = None) -> torch.Tensor:
        """``vertex_idx`` (N,) int64: the last feature propagation (the only per-vertex stage) only
        at those vertices, returning (B, N, C) = those rows of the full output (what the service's
        rewritten graph computes, :func:`drape.graph_rewrite.gather_vertices`)."""
        x0 = [cano_verts, posed_verts]  # reference: cat(cano_verts, body_verts)
        if self.motion:
            x0.append(torch.zeros_like(posed_verts) if velocity is None else scale_velocity(velocity, self.motion_scale))
        feats = [torch.cat(x0, -1)]
        for l in range(self.levels):
            centre = gather(cano_verts, getattr(self, f"sa{l}_vidx"))  # (B, S, 3)
            rel = gather(cano_verts, getattr(self, f"sa{l}_nbr_vidx")) - centre[:, :, None, :]  # (B, S, K, 3)
            grouped = torch.cat([rel, gather(feats[-1], getattr(self, f"sa{l}_nbr"))], -1)
            feats.append(self.sa[l](grouped).amax(2))
        x = feats[-1]
        for i in range(self.levels):
            l = self.levels - 1 - i  # propagate level l -> level l-1
            idx, w, fine = getattr(self, f"fp{l}_idx"), getattr(self, f"fp{l}_w"), feats[l]
            if l == 0 and vertex_idx is not None:
                idx, w, fine = idx[vertex_idx], w[vertex_idx], fine[:, vertex_idx]
            up = interpolate(x, idx, w)
            x = self.fp[i](torch.cat([up, fine], -1))
        return x


# ------------------------------------------------------------------------------------ garment codes


class GarmentCodes(nn.Module):
    """Learnable codes per garment: global (G, Dg) and per template vertex (G, V, Dl), N(0, std)."""

    def __init__(self, num_garments: int, num_verts: int, global_dim: int, local_dim: int, init_std: float = 0.01):
        super().__init__()
        self.global_codes = nn.Parameter(torch.randn(num_garments, global_dim) * init_std)
        self.local_codes = nn.Parameter(torch.randn(num_garments, num_verts, local_dim) * init_std)

    def forward(self, garment: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """garment: (B,) int64 -> code_global (B, Dg), code_local (B, V, Dl)."""
        return self.global_codes[garment], self.local_codes[garment]

    def regulariser(self, garment: torch.Tensor) -> torch.Tensor:
        """mean(global^2) + mean(local^2) over the batch's codes (reference latent_global/local)."""
        g, l = self(garment)
        return (g * g).mean() + (l * l).mean()


# ------------------------------------------------------------------------------------ (2) shape decoder


class ShapeDecoder(nn.Module):
    """POP's per-point shape decoder, evaluated at the template's body points.

    Input per point (reference order): interpolated pose code (C) | canonical xyz + canonical
    face normal (6) | interpolated local garment code (Dl) | global code (Dg) -- 262 in the paper.
    Five shared Dense+BN+Softplus layers (skip: layer 5 sees cat(input, layer 4)), then offset and
    normal heads of three layers each (``decoder.trunk_layers`` = 4 before the skip layer,
    ``decoder.head_layers`` = 2 before each head's output layer, ``decoder.activation`` softplus;
    the ``realtime`` preset has 2, 1 and ReLU).  The local-frame offset is rotated by the
    barycentrically interpolated ``vtransf``, scaled by ``offset_scale`` (0.01) and added to the
    posed point; points on unclothed parts (region 0, baked mask ``point_free``) keep zero offset but still get
    a predicted normal (as in the reference, "so the normal is smooth").

    forward(pose_code, cano_verts, posed_verts, vtransf, code_global, code_local):
        pose_code: (B, V, C) float32 from :class:`PoseEncoder`.
        cano_verts, posed_verts: (B, V, 3) float32.
        vtransf: (B, V, 3, 3) float32 local -> (normalised) world rotations.
        code_global: (B, Dg) float32; code_local: (B, V, Dl) float32.
        returns points (B, P, 3) float32 and unit normals (B, P, 3) over ALL P body points
        (the caller drops the region-2 rows of a garment's cut map).
    """

    def __init__(self, cfg: ModelConfig, tables: dict, pose_dim: int):
        super().__init__()
        _buffers(self, tables, ["point_tri", "point_bary", "point_free"])
        w = cfg.decoder.width
        c_in = pose_dim + 6 + cfg.codes.local_dim + cfg.codes.global_dim
        self.in_dim = c_in
        self.offset_scale = cfg.offset_scale

        act = cfg.decoder.activation

        def d(a, b):
            return Dense(a, b, bias=True, bn=True, act=act)

        t, hd = cfg.decoder.trunk_layers, cfg.decoder.head_layers
        self.trunk = nn.ModuleList([d(c_in, w)] + [d(w, w) for _ in range(t - 1)])
        self.skip = d(c_in + w, w)
        self.offset_head = nn.Sequential(*[d(w, w) for _ in range(hd)], nn.Linear(w, 3))
        self.normal_head = nn.Sequential(*[d(w, w) for _ in range(hd)], nn.Linear(w, 3))

    @property
    def num_points(self) -> int:
        return int(self.point_tri.shape[0])

    def mlp(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, Q, in_dim) features -> local-frame offsets (B, Q, 3), normals (B, Q, 3) (raw)."""
        h = x
        for layer in self.trunk:
            h = layer(h)
        h = self.skip(torch.cat([x, h], -1))
        return self.offset_head(h), self.normal_head(h)

    def decode(self, pose_code, cano_verts, posed_verts, vtransf, code_global, code_local,
               point_idx: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """As ``forward``, optionally on a per-sample subset of body points, with the offsets.

        Args:
            point_idx: None (all P points) or (B, Q) int64 body-point ids per sample.
        Returns:
            dict of points (B, Q, 3), normals (B, Q, 3), offsets (B, Q, 3) (world frame, already
            scaled and masked: the displacement regulariser's input).
        """
        if point_idx is None:
            tri, bary, free = self.point_tri, self.point_bary, self.point_free

            def corners(v):
                return gather(v, tri)  # (B, P, 3, ...)
            bary = bary[None]
            free = free[None]
        else:
            tri, bary, free = self.point_tri[point_idx], self.point_bary[point_idx], self.point_free[point_idx]

            def corners(v):
                return batch_gather(v, tri)

        def interp(v):  # (B, V, C) -> (B, Q, C)
            c = corners(v)
            w = bary.reshape(bary.shape + (1,) * (c.dim() - 3))
            return (c * w).sum(2)

        cano_c = corners(cano_verts)  # (B, Q, 3, 3)
        cano_pts = (cano_c * bary[..., None]).sum(2)
        cano_nml = _triangle_normals(cano_c)
        posed_pts = interp(posed_verts)
        transf = interp(vtransf)  # (B, Q, 3, 3): reference einsum('pijk,pi->pjk'), not re-orthonormalised
        Q = posed_pts.shape[1]
        g = code_global[:, None, :].expand(-1, Q, -1)
        x = torch.cat([interp(pose_code), cano_pts, cano_nml, interp(code_local), g], -1)
        off_local, nml_local = self.mlp(x)
        # R @ v as a broadcast multiply + sum over the last axis: the same sum as the matmul, which
        # both runtimes ran as a slow batched (3 x 3) @ (3 x 1) product over ~20k points
        offsets = (transf * off_local[..., None, :]).sum(-1) * (self.offset_scale * free[..., None])
        normals = _unit((transf * nml_local[..., None, :]).sum(-1))
        return {"points": posed_pts + offsets, "normals": normals, "offsets": offsets}

    def forward(self, pose_code, cano_verts, posed_verts, vtransf, code_global, code_local):
        out = self.decode(pose_code, cano_verts, posed_verts, vtransf, code_global, code_local)
        return out["points"], out["normals"]


# ------------------------------------------------------------------------------------ (3) generator


class PartEncoder(nn.Module):
    """Eg: style per leg part from fixed samples of the 4 leg parts of the posed body.

    Global feature: PointNet (Dense+BN+SE+ReLU, last layer Dense+BN) over all 4*M posed points +
    normals, max-pooled, then Dense+BN+ReLU.  Part feature: a PointNet++ shared by the parts
    (``use_xyz=False``: features are posed xyz + normal; grouping tables in canonical space), whose
    last level is max-pooled.  style = cat(part feature, global feature).

    forward(posed_verts, velocity=None): (B, V, 3) float32 [, (B, V, 3) m/s with ``motion``, None =
    zeros] -> style (B, 4, D) float32, D = ``cfg.style_dim``.  ``motion``: each sample's features are
    posed xyz + normal + velocity (interpolated like the xyz), 9 channels.
    """

    def __init__(self, cfg: PartEncoderConfig, tables: dict, se_reduction: int = 16, motion: bool = False,
                 motion_scale: float = 1.0):
        super().__init__()
        self.motion = motion
        self.motion_scale = float(motion_scale)
        _buffers(self, tables, ["part_tri", "part_bary"])
        self.levels = len(cfg.sa_points)
        _buffers(self, tables, [f"part_sa{l}_nbr" for l in range(self.levels)])
        c_in = 9 if motion else 6
        layers, c = [], c_in
        for i, w in enumerate(cfg.global_mlp):
            last = i == len(cfg.global_mlp) - 1
            layers.append(Dense(c, w, bias=True, bn=True, act="none"))
            layers.append(nn.Identity() if last else SqueezeExcite(w, se_reduction))
            layers.append(nn.Identity() if last else nn.ReLU())
            c = w
        self.global_mlp = nn.Sequential(*layers)
        self.global_fc = Dense(c, cfg.global_fc, bias=True, bn=True, act="relu")
        self.sa = nn.ModuleList()
        c = c_in
        for mlp in cfg.sa_mlps:
            self.sa.append(shared_mlp(c, mlp))
            c = mlp[-1]
        self.style_dim = c + cfg.global_fc

    def forward(self, posed_verts: torch.Tensor, velocity: torch.Tensor | None = None) -> torch.Tensor:
        B = posed_verts.shape[0]
        corners = gather(posed_verts, self.part_tri)  # (B, 4M, 3, 3)
        pts = (corners * self.part_bary[None, :, :, None]).sum(2)
        feats = [pts, _triangle_normals(corners)]  # (B, 4M, 6) posed xyz + normal
        if self.motion:
            if velocity is None:
                feats.append(torch.zeros_like(pts))
            else:
                vel = (gather(velocity, self.part_tri) * self.part_bary[None, :, :, None]).sum(2)
                feats.append(scale_velocity(vel, self.motion_scale))
        x = torch.cat(feats, -1)
        glob = self.global_fc(self.global_mlp(x).amax(1))  # (B, Dglob)
        h = x
        for l in range(self.levels):
            h = self.sa[l](gather(h, getattr(self, f"part_sa{l}_nbr"))).amax(2)  # (B, 4 S_l, C)
        part = h.reshape(B, NUM_LEG_PARTS, -1, h.shape[-1]).amax(2)  # (B, 4, C)
        return torch.cat([part, glob[:, None, :].expand(-1, NUM_LEG_PARTS, -1)], -1)


class PatchDecoder(nn.Module):
    """One SpareNet GridDecoder: 2 -> widths -> 6, each hidden layer Linear -> AdaIN -> BN -> SE -> ReLU,
    output Linear -> tanh (xyz in posed space, bounded to [-1, 1] m, and a raw normal)."""

    def __init__(self, widths: Sequence[int], se_reduction: int = 16):
        super().__init__()
        self.widths = tuple(widths)
        c = 2
        self.linears = nn.ModuleList()
        self.bns = nn.ModuleList()
        self.ses = nn.ModuleList()
        for w in widths:
            self.linears.append(nn.Linear(c, w))
            self.bns.append(BatchNormLast(w))
            self.ses.append(SqueezeExcite(w, se_reduction))
            c = w
        self.out = nn.Linear(c, 6)

    def forward(self, grid: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """grid (B, M, 2), params (B, 2 * sum(widths)) -> (B, M, 6) in [-1, 1]."""
        x, off = grid, 0
        for lin, bn, se, w in zip(self.linears, self.bns, self.ses, self.widths):
            mean, std = params[:, off:off + w], params[:, off + w:off + 2 * w]
            off += 2 * w
            x = torch.relu(se(bn(adain(lin(x), mean, std))))
        return self._output(x)

    def _output(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type in ("cpu", "cuda") and torch.is_autocast_enabled(x.device.type):  # not on "meta"
            # mixed-precision training: the absolute xyz come out of this layer, and bf16 would
            # round them to ~4 mm at 1 m, so the output layer runs in fp32
            with torch.autocast(x.device.type, enabled=False):
                return torch.tanh(self.out(x.float()))
        return torch.tanh(self.out(x))

    def forward_stats(self, grid: torch.Tensor, query: torch.Tensor, params: torch.Tensor, eps: float = 1e-5):
        """The decoder at ``query`` (B, Q, 2) with every instance norm's statistics (and the
        squeeze-excite mean) taken over ``grid`` (B, S, 2), BatchNorm at its running statistics:
        one patch of :meth:`export.graphs.FusedGenerator.forward_plan`, differentiable (tested equal).
        params (B, 2 * sum(widths)) -> (B, Q, 6) in [-1, 1]."""
        xs, xq, off = grid, query, 0
        for lin, bn, se, w in zip(self.linears, self.bns, self.ses, self.widths):
            mean, std = params[:, None, off:off + w], params[:, None, off + w:off + 2 * w]
            off += 2 * w
            hs, hq = lin(xs), lin(xq)
            mu = hs.mean(1, keepdim=True)
            r = torch.rsqrt(((hs - mu) ** 2).mean(1, keepdim=True) + eps)
            a = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
            c = bn.bias - bn.running_mean * a
            ys = ((hs - mu) * r * std + mean) * a + c
            yq = ((hq - mu) * r * std + mean) * a + c
            gate = torch.sigmoid(se.fc2(torch.relu(se.fc1(ys.mean(1)))))[:, None, :]
            xs, xq = torch.relu(ys * gate), torch.relu(yq * gate)
        return self._output(xq)


class Generator(nn.Module):
    """Free-form generator G with its part encoder Eg.

    K patch decoders (not shared), patch i styled by leg part i // (K / 4).  AdaIN parameters come
    from one MLP shared by all patches (Linear -> ReLU -> Linear) applied to the part style; with
    ``condition_on_garment`` the garment's global code is concatenated to the style first (the
    reference passes the code but leaves its concatenation commented out; a multi-garment model
    needs it).

    forward(cano_verts, posed_verts, code_global, grid):
        cano_verts: (B, V, 3) float32 (unused: grouping is baked; kept for a uniform interface).
        posed_verts: (B, V, 3) float32 normalised posed vertices.
        code_global: (B, Dg) float32 garment code.
        grid: (M, 2) or (B, M, 2) float32 UV points of one patch in [-1, 1]^2 (:func:`unit_grid`);
            M sets the density: K * M points come out.
        velocity: (B, V, 3) float32 m/s or None (``model.motion`` only; None = a still pose).
        returns points (B, K*M, 3) float32 (posed, normalised frame) and unit normals (B, K*M, 3);
        patch i is rows i*M .. (i+1)*M-1.
    """

    def __init__(self, cfg: ModelConfig, tables: dict):
        super().__init__()
        gc: GeneratorConfig = cfg.generator
        if gc.num_patches % NUM_LEG_PARTS:
            raise ValueError(f"generator.num_patches must be a multiple of {NUM_LEG_PARTS}, got {gc.num_patches}")
        self.part_encoder = PartEncoder(cfg.parts, tables, gc.se_reduction, motion=cfg.motion,
                                        motion_scale=cfg.motion_scale)
        self.condition_on_garment = gc.condition_on_garment
        s = self.part_encoder.style_dim + (cfg.codes.global_dim if gc.condition_on_garment else 0)
        self.adain_mlp = nn.Sequential(nn.Linear(s, gc.adain_hidden), nn.ReLU(),
                                       nn.Linear(gc.adain_hidden, 2 * sum(gc.widths)))
        self.patches = nn.ModuleList([PatchDecoder(gc.widths, gc.se_reduction) for _ in range(gc.num_patches)])
        self.per_part = gc.num_patches // NUM_LEG_PARTS

    @property
    def K(self) -> int:
        """The number of patches."""
        return len(self.patches)

    def style(self, posed_verts, code_global, velocity=None):
        """(B, 4, D [+ Dg]) each leg part's style: the part encoder's, with the garment code when
        ``condition_on_garment`` (what the AdaIN MLP reads)."""
        style = self.part_encoder(posed_verts, velocity)  # (B, 4, D)
        if self.condition_on_garment:
            style = torch.cat([style, code_global[:, None, :].expand(-1, NUM_LEG_PARTS, -1)], -1)
        return style

    def _params(self, posed_verts, code_global, velocity):
        return self.adain_mlp(self.style(posed_verts, code_global, velocity))  # (B, 4, 2 * sum(widths))

    def grid_points(self, params, grid):
        """The patches on ``grid`` (M, 2) or (B, M, 2) from the AdaIN parameters ``params`` (B, 4,
        2 * sum(widths)) -> points, unit normals (B, K*M, 3) (:meth:`forward` after its parameters)."""
        if grid.dim() == 2:
            grid = grid[None].expand(params.shape[0], -1, -1)
        out = torch.cat([p(grid, params[:, i // self.per_part]) for i, p in enumerate(self.patches)], 1)
        return out[..., :3], _unit(out[..., 3:])

    def forward(self, cano_verts, posed_verts, code_global, grid, velocity=None):
        return self.grid_points(self._params(posed_verts, code_global, velocity), grid)

    def forward_plan(self, cano_verts, posed_verts, code_global, grid, query, query_patch, velocity=None):
        """The generator on a sampling plan, differentiable (``train.plan_sampling``): the training
        twin of :meth:`export.graphs.FusedGenerator.forward_plan` (same arguments and output;
        tested equal), BatchNorm at its running statistics.

        grid: (S, 2) the statistics grid; query: (R, Mq, 2) UV rows; query_patch: (R,) int64 ->
        points, normals (B, R*Mq, 3), row ``r*Mq + m`` is query[r, m]."""
        return self.plan_points(self._params(posed_verts, code_global, velocity), grid, query, query_patch)

    def plan_points(self, params, grid, query, query_patch):
        """:meth:`forward_plan` from the part styles' AdaIN parameters (B, 4, 2 * sum(widths))
        (``_params``: training computes them for the whole batch, whose BatchNorm statistics they
        need, and decodes each garment's plan for its own samples)."""
        B = params.shape[0]
        R, Mq, _ = query.shape
        gs = grid[None].expand(B, -1, -1)
        pieces, order = [], []
        for k, p in enumerate(self.patches):
            rows = torch.nonzero(query_patch == k).flatten()
            if rows.numel():
                q = query[rows].reshape(1, -1, 2).expand(B, -1, -1)
                pieces.append(p.forward_stats(gs, q, params[:, k // self.per_part]).reshape(B, len(rows), Mq, 6))
                order.append(rows)
        out = torch.cat(pieces, 1)[:, torch.argsort(torch.cat(order))].reshape(B, R * Mq, 6)
        return out[..., :3], _unit(out[..., 3:])


# ------------------------------------------------------------------------------------ the whole model


class DrapeModel(nn.Module):
    """Pose encoder + shape decoder + garment codes (+ generator unless ``deform-only``).

    Buffers: ``cut_labels`` (G, P) uint8 cut map per garment (0 unclothed, 1 deformed,
    2 generated); ``num_generated`` (G,) int64.

    Variants: ``hybrid`` drops region-2 body points and adds generated points; ``deform-only`` has
    no generator (region 2 is deformed body points); ``no-cutmap`` keeps all body points and adds
    generated points.
    """

    def __init__(self, cfg: ModelConfig, tables: dict, num_verts: int, cut_labels: np.ndarray,
                 num_generated: Sequence[int], variant: Variant = "hybrid"):
        super().__init__()
        from .config import VARIANTS

        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        self.variant = variant
        self.cfg = cfg
        cut_labels = np.asarray(cut_labels, np.uint8)
        P = len(tables["point_tri"])
        if cut_labels.ndim != 2 or cut_labels.shape[1] != P:
            raise ValueError(f"cut_labels must be (G, {P}), got {cut_labels.shape}")
        self.register_buffer("cut_labels", torch.as_tensor(cut_labels))
        self.register_buffer("num_generated", torch.as_tensor(np.asarray(num_generated, np.int64)))
        self.pose_encoder = PoseEncoder(cfg.pose, tables, motion=cfg.motion, motion_scale=cfg.motion_scale)
        self.decoder = ShapeDecoder(cfg, tables, self.pose_encoder.code_dim)
        self.codes = GarmentCodes(len(cut_labels), num_verts, cfg.codes.global_dim, cfg.codes.local_dim,
                                  cfg.codes.init_std)
        self.generator = Generator(cfg, tables) if variant != "deform-only" else None

    @property
    def num_garments(self) -> int:
        return int(self.cut_labels.shape[0])

    def body_point_mask(self, garment: torch.Tensor) -> torch.Tensor:
        """(B, P) bool: the body points this variant outputs for each sample's garment."""
        labels = self.cut_labels[garment]
        if self.variant == "hybrid":
            return labels != 2
        return torch.ones_like(labels, dtype=torch.bool)

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameters by optimiser group: deformer (Ed + decoder), generator (Eg + G), codes."""
        groups = {"deformer": list(self.pose_encoder.parameters()) + list(self.decoder.parameters()),
                  "generator": list(self.generator.parameters()) if self.generator is not None else [],
                  "codes": list(self.codes.parameters())}
        return groups

    def forward(self, cano_verts: torch.Tensor, posed_verts: torch.Tensor, vtransf: torch.Tensor,
                garment: torch.Tensor, point_idx: torch.Tensor | None = None,
                grid: torch.Tensor | None = None, velocity: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """One batch.

        Args:
            cano_verts, posed_verts: (B, V, 3) float32; vtransf: (B, V, 3, 3) float32.
            garment: (B,) int64 garment index.
            point_idx: (B, Q) int64 body points to decode, or None for all P.
            grid: (M, 2) patch grid, or None to skip the generator.
            velocity: (B, V, 3) float32 m/s (``cfg.motion``; None = zeros, a still pose).
        Returns:
            dict: body_points, body_normals, body_offsets (B, Q, 3); gen_points, gen_normals
            (B, K*M, 3) when the generator runs; code_reg () garment-code L2.
        """
        pose_code = self.pose_encoder(cano_verts, posed_verts, velocity=velocity)
        g, l = self.codes(garment)
        body = self.decoder.decode(pose_code, cano_verts, posed_verts, vtransf, g, l, point_idx)
        out = {"body_points": body["points"], "body_normals": body["normals"], "body_offsets": body["offsets"],
               "code_reg": (g * g).mean() + (l * l).mean()}
        if self.generator is not None and grid is not None:
            out["gen_points"], out["gen_normals"] = self.generator(cano_verts, posed_verts, g, grid, velocity)
        return out


def count_parameters(module: nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())
