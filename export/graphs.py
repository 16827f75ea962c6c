"""The modules that become the bundle's graphs, and the graphs' input/output specs.

Three graphs (docs/BUNDLE.md):

=============== ======================================================== =========================
graph           inputs                                                   outputs
=============== ======================================================== =========================
pose_encoder    cano_verts (B,V,3), posed_verts (B,V,3) [, velocity]     pose_code (B,V,C)
shape_decoder   pose_code (B,V,C), cano_verts, posed_verts (B,V,3),      points, normals (B,P,3)
                vtransf (B,V,3,3), code_global (B,Cg), code_local
                (B,V,Cl)
generator       cano_verts, posed_verts (B,V,3), code_global (B,Cg),     points, normals (B,KM,3)
                grid (M,2) [, velocity (B,V,3)]
=============== ======================================================== =========================

``velocity`` (m/s, normalised frame) only for a ``model.motion`` model.

Before export every BatchNorm is folded: the ones after a Linear into the Linear
(:func:`models.networks.fold_batchnorm_`), the generator's (after AdaIN, before squeeze-excite)
into the AdaIN scale and shift (:class:`FusedGenerator`).  The generator's K patch decoders, K
separate modules in PyTorch, become one decoder with stacked (K, C_in, C_out) weights and batched
MatMuls, so the graph has no per-patch copies; row ``k*M + m`` is grid point m of patch k, exactly
as the PyTorch model concatenates them.  The template's index tables are buffers, so they become
graph constants.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from drape.bundle_format import GRAPH_NAMES, TensorInfo, expected_graph_specs  # noqa: F401
from models.networks import NUM_LEG_PARTS, Dense, DrapeModel, Generator, _unit, fold_batchnorm_

BATCH, GRID, GEN_POINTS = "B", "M", "KM"


#: a graph input or output as the exporter writes it (the bundle format's record)
TensorSpec = TensorInfo


class FusedGenerator(nn.Module):
    """:class:`models.networks.Generator` in eval mode, BatchNorm folded, K patches batched.

    forward(cano_verts, posed_verts, code_global, grid[, velocity]) -> points (B, K*M, 3), normals (B, K*M, 3);
    the same values as the source generator (up to float rounding).  ``cano_verts`` is unused (the
    grouping is baked in), kept so the graph has the documented inputs.
    """

    def __init__(self, gen: Generator):
        super().__init__()
        gen = copy.deepcopy(gen).eval()
        fold_batchnorm_(gen.part_encoder)
        self.part_encoder = gen.part_encoder
        self.adain_mlp = gen.adain_mlp
        self.condition_on_garment = gen.condition_on_garment
        patches = list(gen.patches)
        self.K = len(patches)
        self.widths = patches[0].widths
        self.layers = len(self.widths)
        per_part = gen.per_part
        self.register_buffer("patch_part", torch.arange(self.K) // per_part)
        with torch.no_grad():
            for i in range(self.layers):
                lin = [p.linears[i] for p in patches]
                bn = [p.bns[i] for p in patches]
                se = [p.ses[i] for p in patches]
                self.register_buffer(f"w{i}", torch.stack([l.weight.t() for l in lin]).contiguous())  # (K, Cin, C)
                self.register_buffer(f"b{i}", torch.stack([l.bias for l in lin])[:, None, :].contiguous())  # (K, 1, C)
                a = torch.stack([m.weight / torch.sqrt(m.running_var + m.eps) for m in bn])  # (K, C)
                c = torch.stack([m.bias - m.running_mean * (m.weight / torch.sqrt(m.running_var + m.eps))
                                 for m in bn])
                self.register_buffer(f"bn_scale{i}", a.contiguous())
                self.register_buffer(f"bn_shift{i}", c.contiguous())
                self.register_buffer(f"se1_{i}", torch.stack([s.fc1.weight.t() for s in se]).contiguous())  # (K, C, h)
                self.register_buffer(f"se2_{i}", torch.stack([s.fc2.weight.t() for s in se]).contiguous())  # (K, h, C)
            self.register_buffer("w_out", torch.stack([p.out.weight.t() for p in patches]).contiguous())  # (K, C, 6)
            self.register_buffer("b_out", torch.stack([p.out.bias for p in patches])[:, None, :].contiguous())
        self.eps = 1e-5  # models.networks.adain's default

    def _adain_params(self, posed_verts, code_global, velocity=None):
        """(B, K, 2 * sum(widths)) each patch's AdaIN parameters (its leg part's style)."""
        style = self.part_encoder(posed_verts, velocity)  # (B, 4, D)
        if self.condition_on_garment:
            style = torch.cat([style, code_global[:, None, :].expand(-1, NUM_LEG_PARTS, -1)], -1)
        return torch.index_select(self.adain_mlp(style), 1, self.patch_part)

    def forward(self, cano_verts, posed_verts, code_global, grid, velocity=None):
        B = posed_verts.shape[0]
        params = self._adain_params(posed_verts, code_global, velocity)  # (B, K, 2 * sum(widths))
        off = 0
        x = grid
        for i, w in enumerate(self.widths):
            mean, std = params[..., off:off + w], params[..., off + w:off + 2 * w]  # (B, K, C)
            off += 2 * w
            scale, shift = getattr(self, f"bn_scale{i}"), getattr(self, f"bn_shift{i}")
            mean = mean * scale + shift  # BatchNorm(eval) after AdaIN, folded into AdaIN's affine
            std = std * scale
            if i == 0:
                x = self._first_layer(grid, mean, std)
                continue
            x = torch.matmul(x, getattr(self, f"w{i}")) + getattr(self, f"b{i}")  # (B, K, M, C)
            mu = x.mean(-2, keepdim=True)
            xc = x - mu
            var = (xc * xc).mean(-2, keepdim=True)
            x = xc * torch.rsqrt(var + self.eps) * std[:, :, None, :] + mean[:, :, None, :]  # (B, K, M, C)
            s = torch.relu(torch.matmul(x.mean(-2, keepdim=True), getattr(self, f"se1_{i}")))
            x = torch.relu(x * torch.sigmoid(torch.matmul(s, getattr(self, f"se2_{i}"))))
        out = torch.tanh(torch.matmul(x, self.w_out) + self.b_out)  # (B, K, M, 6)
        out = out.reshape(B, -1, 6)
        return out[..., :3], _unit(out[..., 3:])

    def forward_plan(self, cano_verts, posed_verts, code_global, grid, query, query_patch, velocity=None):
        """The generator on a sampling plan: any UV points per patch, normalised by a fixed grid's
        statistics.

        The patch decoders' instance norms take their statistics over the points they are given, so
        the plain :meth:`forward` must be given a regular grid.  Here ``grid`` only sets the
        statistics (per patch and layer: the mean and variance of its features); the points that
        come out are those of ``query``, rows of UV points each decoded by patch ``query_patch[r]``
        with those statistics, so every patch can get as many points as its surface needs
        (:mod:`export.sampling_plan`).  With ``query = grid`` tiled K times and ``query_patch =
        arange(K)`` it is :meth:`forward` (tested).  The squeeze-excite gates are the AdaIN means'
        (normalised features have zero mean), so they need no statistics.

        Args:
            grid: (S, 2) float32 the statistics grid (:func:`drape.bundle_format.unit_grid`).
            query: (R, Mq, 2) float32 UV points in [-1, 1]^2, R rows of Mq.
            query_patch: (R,) int64 the patch of each row, in 0..K-1.
        Returns:
            points (B, R*Mq, 3) float32 (posed, normalised frame) and unit normals (B, R*Mq, 3); row
            ``r*Mq + m`` is query[r, m].
        """
        B = posed_verts.shape[0]
        params = self._adain_params(posed_verts, code_global, velocity)  # (B, K, 2 * sum(widths))
        off = 0
        xs = xq = None
        last = len(self.widths) - 1
        for i, w in enumerate(self.widths):
            mean, std = params[..., off:off + w], params[..., off + w:off + 2 * w]  # (B, K, C)
            off += 2 * w
            scale, shift = getattr(self, f"bn_scale{i}"), getattr(self, f"bn_shift{i}")
            mean = mean * scale + shift
            std = std * scale
            if i == 0:
                gm, gc, wu, wv, bias = self._first_layer_terms(grid, mean, std)
                if i < last:
                    xs = torch.relu(gc[:, 0:1] * wu + gc[:, 1:2] * wv + bias)  # (B, K, S, C0)
                qc = query - gm  # (R, Mq, 2)
                xq = torch.relu(qc[..., 0:1] * torch.index_select(wu, 1, query_patch)
                                + qc[..., 1:2] * torch.index_select(wv, 1, query_patch)
                                + torch.index_select(bias, 1, query_patch))  # (B, R, Mq, C0)
                continue
            s = torch.relu(torch.matmul(mean[:, :, None, :], getattr(self, f"se1_{i}")))  # (B, K, 1, h)
            gate = torch.sigmoid(torch.matmul(s, getattr(self, f"se2_{i}")))  # (B, K, 1, C)
            W, b = getattr(self, f"w{i}"), getattr(self, f"b{i}")  # (K, Cin, C), (K, 1, C)
            xs = torch.matmul(xs, W) + b  # (B, K, S, C)
            mu = xs.mean(-2, keepdim=True)
            xc = xs - mu
            a = torch.rsqrt((xc * xc).mean(-2, keepdim=True) + self.eps) * std[:, :, None, :] * gate  # (B, K, 1, C)
            c = mean[:, :, None, :] * gate - mu * a
            if i < last:
                xs = torch.relu(xs * a + c)
            xq = torch.matmul(xq, torch.index_select(W, 0, query_patch)) + torch.index_select(b, 0, query_patch)
            xq = torch.relu(xq * torch.index_select(a, 1, query_patch) + torch.index_select(c, 1, query_patch))
        out = torch.tanh(torch.matmul(xq, torch.index_select(self.w_out, 0, query_patch))
                         + torch.index_select(self.b_out, 0, query_patch))  # (B, R, Mq, 6)
        out = out.reshape(B, -1, 6)
        return out[..., :3], _unit(out[..., 3:])

    def _first_layer(self, grid, mean, std):
        """Layer 0 (Linear -> AdaIN -> BN -> squeeze-excite -> ReLU) in closed form, one MatMul.

        Its input is the 2-D grid, so the instance norm's statistics over the M grid points are
        those of a linear map of the grid: mean ``g_mean @ W + b`` and per-channel variance
        ``w_c^T Cov(grid) w_c`` (2 x 2 covariance), exactly; the normalised features have zero mean,
        so the squeeze-excite mean is AdaIN's ``mean`` itself.  What is left is
        ``relu((grid - g_mean) @ (W * r * std * gate) + mean * gate)``, per-frame weights on the two
        grid coordinates, one fused element-wise pass instead of a MatMul and ~10 element-wise passes
        and reductions over every (K, M, C0) feature (:meth:`_first_layer_reference` is the plain
        form it is tested against).

        grid (M, 2); mean, std (B, K, C0) after the folded BatchNorm -> (B, K, M, C0).
        """
        _, gc, wu, wv, bias = self._first_layer_terms(grid, mean, std)
        # u * wu + v * wv as broadcast element-wise ops, not a K = 2 MatMul: OpenVINO fuses the chain
        # (and the Cast to bf16 of the next MatMul) into one pass that writes the (B, K, M, C0) features
        # once; a MatMul wrote them in f32 and a second pass re-read them (1.7 + 1.9 ms, one thread)
        return torch.relu(gc[:, 0:1] * wu + gc[:, 1:2] * wv + bias)

    def _first_layer_terms(self, grid, mean, std):
        """:meth:`_first_layer`'s closed form: (the grid's mean (1, 2), the grid minus it (M, 2), the
        per-frame weights on u and on v (B, K, 1, C0) each, the bias (B, K, 1, C0)); layer 0 of a
        point (u, v) of any set normalised by ``grid``'s statistics is
        ``relu(((u, v) - mean) . (wu, wv) + bias)``."""
        gm = grid.mean(0, keepdim=True)  # (1, 2)
        gc = grid - gm  # (M, 2)
        cov = torch.matmul(gc.t(), gc) / grid.shape[0]  # (2, 2)
        w0 = self.w0  # (K, 2, C0)
        var = (torch.matmul(cov, w0) * w0).sum(1)  # (K, C0): w_c^T Cov w_c
        r = torch.rsqrt(var + self.eps)  # (K, C0)
        s = torch.relu(torch.matmul(mean[:, :, None, :], self.se1_0))  # (B, K, 1, h)
        gate = torch.sigmoid(torch.matmul(s, self.se2_0))[:, :, 0, :]  # (B, K, C0)
        g = r * std * gate  # (B, K, C0)
        wu, wv = ((w0[:, j, :] * g)[:, :, None, :] for j in (0, 1))  # (B, K, 1, C0) each
        return gm, gc, wu, wv, (mean * gate)[:, :, None, :]

    def _first_layer_reference(self, grid, mean, std):
        """The plain layer 0 (what the model computes): the same arguments and result as
        :meth:`_first_layer`."""
        x = torch.matmul(grid, self.w0) + self.b0  # (K, M, C0): the grid is shared by the batch
        mu = x.mean(-2, keepdim=True)
        xc = x - mu
        var = (xc * xc).mean(-2, keepdim=True)
        x = xc * torch.rsqrt(var + self.eps) * std[:, :, None, :] + mean[:, :, None, :]  # (B, K, M, C)
        s = torch.relu(torch.matmul(x.mean(-2, keepdim=True), self.se1_0))
        return torch.relu(x * torch.sigmoid(torch.matmul(s, self.se2_0)))


#: above this, softplus(x) = x in float32 (log1p(exp(-15)) = 3.1e-7 < half an ulp of 15)
SOFTPLUS_LINEAR_FROM = 15.0


def export_softplus(x: torch.Tensor) -> torch.Tensor:
    """Softplus in 5 element-wise ONNX ops: ``max(x, log(1 + exp(min(x, 15))))``.

    The model's export form ``relu(x) + log1p(exp(-|x|))`` takes 7 (Relu, Abs, Neg, Exp, Add,
    Log, Add); on this CPU the 5-op form ran a (1, 47911, 128) activation in 34 ms against 44 ms
    (ONNX Runtime, one thread; the Softplus op itself took 100 ms), and the shape decoder is
    bound by these element-wise passes, not by its MatMuls.  Max error against float64 softplus:
    1.1e-6 (7-op form: 5.4e-7); parity against the PyTorch model is checked as for every graph.
    """
    return torch.maximum(x, torch.log1p(torch.exp(torch.clamp(x, max=SOFTPLUS_LINEAR_FROM))))


class PlanGenerator(nn.Module):
    """:meth:`FusedGenerator.forward_plan` as a graph: forward(cano_verts, posed_verts, code_global,
    grid, query, query_patch[, velocity]) -> points, normals (B, R*Mq, 3)."""

    def __init__(self, gen: FusedGenerator):
        super().__init__()
        self.gen = gen
        self.K = gen.K

    def forward(self, cano_verts, posed_verts, code_global, grid, query, query_patch, velocity=None):
        return self.gen.forward_plan(cano_verts, posed_verts, code_global, grid, query, query_patch, velocity)


class MotionPoseEncoder(nn.Module):
    """A ``model.motion`` pose encoder with the graph's argument order: forward(cano_verts,
    posed_verts, velocity) -> pose_code (B, V, C)."""

    def __init__(self, enc: nn.Module):
        super().__init__()
        self.enc = enc

    def forward(self, cano_verts, posed_verts, velocity):
        return self.enc(cano_verts, posed_verts, velocity=velocity)


def export_modules(model: DrapeModel, generator_plan: bool = False) -> dict[str, nn.Module]:
    """Folded, eval-mode copies of the model's graphs (the model itself is left untouched);
    ``generator_plan``: the generator as :class:`PlanGenerator`."""
    m = copy.deepcopy(model).eval()
    fold_batchnorm_(m.pose_encoder)
    fold_batchnorm_(m.decoder)
    for d in m.decoder.modules():
        if isinstance(d, Dense) and d.act_name == "softplus":
            d._act = export_softplus
    out = {"pose_encoder": MotionPoseEncoder(m.pose_encoder) if m.cfg.motion else m.pose_encoder,
           "shape_decoder": m.decoder}
    if m.generator is not None:
        out["generator"] = FusedGenerator(m.generator)
        if generator_plan:
            out["generator"] = PlanGenerator(out["generator"])
    for mod in out.values():
        mod.eval()
        for p in mod.parameters():
            p.requires_grad_(False)
    return out


def graph_specs(model: DrapeModel, generator_plan: bool = False) -> dict[str, dict[str, list[TensorSpec]]]:
    """Input/output specs of each graph of a model, in the order of the forward arguments: the
    bundle format's :func:`drape.bundle_format.expected_graph_specs` for this model's sizes (the
    exported generator keeps its optional ``cano_verts``)."""
    V = int(model.codes.local_codes.shape[1])
    P = model.decoder.num_points
    C = model.pose_encoder.code_dim
    Cg, Cl = int(model.codes.global_codes.shape[1]), int(model.codes.local_codes.shape[2])
    table = expected_graph_specs(V, P, C, Cg, Cl, motion=model.cfg.motion, generator_plan=generator_plan)
    names = [g for g in GRAPH_NAMES if g != "generator" or model.generator is not None]
    return {g: {side: [TensorSpec(n, tuple(shape), dtype) for n, shape, dtype, _optional in table[g][side]]
                for side in ("inputs", "outputs")} for g in names}
