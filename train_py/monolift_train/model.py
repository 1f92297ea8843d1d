"""The MonoLift student and teacher (paper section 4.1, 4.2.1).

Shapes use B batch, H history frames, F = B*H frames, N spatial tokens per frame,
D token width, A action dims, T = 1 + 2H decoder positions.

Student:  rgb uint8 [B,H,h,w,3] -> encoder E -> F_spa^S [F,N,D]
          -> decoder over [lang, s_1, a_1, ..., s_H, a_H] (cross-attending to the spatial
             tokens) -> F_tem^S [B,H,D] and the last action feature [B,D]
          -> MLP head -> Gaussian (mean, std) [B,A]
Teacher:  E(rgb), E(depth heatmap) with the same weights -> Dual-Path Cross-Modal Fusion
          -> F_spa^T [F,N,D] -> the same decoder and head.

Every module initialises its own weights (no deep copies), so no two parameter tensors
start equal and an ONNX export of a fresh model keeps every initializer.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .config import Config, ModelConfig
from .fused import group_norm_relu_max_pool
from .norm_kernel import group_norm_act, stem_group_norm_relu_max_pool

# --------------------------------------------------------------------------------------
# Encoder: ResNet-18-style, GroupNorm, trained from scratch
# --------------------------------------------------------------------------------------


class GroupNorm(nn.GroupNorm):
    """GroupNorm that exports as plain Reduce/Sub/Mul ops.

    The legacy ONNX exporter lowers ``nn.GroupNorm`` through InstanceNormalization on a
    reshaped tensor; writing the statistics out keeps the graph to ops every runtime we
    target implements. Same maths as ``F.group_norm`` (biased variance), arranged for the
    edge: the statistics and the affine parameters are first combined into one scale and
    one shift per channel (tensors of n x c values), so the feature map itself is touched by
    the two reductions, one subtract and square, and a single multiply-add — no per-element
    division, no separate normalise and affine passes.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not torch.onnx.is_in_onnx_export():
            return F.group_norm(x, self.num_groups, self.weight, self.bias, self.eps)
        return group_norm_edge(x, self.num_groups, self.weight, self.bias, self.eps)


def group_norm_edge(x: torch.Tensor, groups: int, weight: torch.Tensor, bias: torch.Tensor, eps: float) -> torch.Tensor:
    """``F.group_norm`` as the export writes it (see :class:`GroupNorm`)."""
    n, c, h, w = x.shape
    g = x.reshape(n, groups, -1)  # (n, G, c/G*h*w)
    mean = g.mean(dim=2, keepdim=True)  # (n, G, 1)
    d = g - mean
    var = (d * d).mean(dim=2, keepdim=True)
    inv = 1.0 / torch.sqrt(var + eps)  # (n, G, 1): small
    per_channel = (n, groups, c // groups)
    scale = inv.expand(per_channel).reshape(n, c) * weight  # (n, c)
    shift = bias - mean.expand(per_channel).reshape(n, c) * scale
    return x * scale.reshape(n, c, 1, 1) + shift.reshape(n, c, 1, 1)


class BasicBlock(nn.Module):
    """ResNet BasicBlock: two 3x3 convolutions and a (projected) identity shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int, groups: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = GroupNorm(groups, c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = GroupNorm(groups, c_out)
        self.shortcut = None
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), GroupNorm(groups, c_out))

    fused_norm = False
    """Training only (``train.fused_norm``): the GroupNorms (+ ReLU, + the residual) through the
    C++ kernels of ``norm_kernel.py``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fused_norm and self.training and not torch.onnx.is_in_onnx_export():
            return self._forward_fused(x)
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        skip = x if self.shortcut is None else self.shortcut(x)
        return F.relu(y + skip)

    def _forward_fused(self, x: torch.Tensor) -> torch.Tensor:
        """The same maths as :meth:`forward`. relu(norm1(.)) feeds only conv2, so it keeps the
        convolution's dtype (bf16 under autocast: what autocast's cast before conv2 makes of
        the fp32 value); the residual stream stays fp32, as autocast's fp32 GroupNorm gives it."""
        n1, n2 = self.norm1, self.norm2
        h = self.conv1(x)
        y = group_norm_act(h, n1.num_groups, n1.weight, n1.bias, n1.eps, relu=True, out_dtype=h.dtype)
        h = self.conv2(y)
        if self.shortcut is None:
            skip = x
        else:
            conv, ns = self.shortcut[0], self.shortcut[1]
            skip = group_norm_act(conv(x), ns.num_groups, ns.weight, ns.bias, ns.eps, relu=False)
        return group_norm_act(h, n2.num_groups, n2.weight, n2.bias, n2.eps, relu=True, skip=skip)


class SpatialEncoder(nn.Module):
    """E(.): uint8 frames -> spatial tokens. Per frame, no cross-frame interaction.

    Input  [B, H, h, w, 3] uint8 (RGB or a heatmap), normalised here to [-1, 1].
    Output [B*H, N, D] float, frame-major: row b*H + t is frame t of sample b.
    """

    def __init__(self, m: ModelConfig):
        super().__init__()
        self.image_size = m.image_size
        self.stem = nn.Sequential(
            nn.Conv2d(3, m.stem_channels, 7, 2, 3, bias=False),
            GroupNorm(m.norm_groups, m.stem_channels),
            nn.ReLU(),
            nn.MaxPool2d(3, 2, 1),
        )
        stages = []
        c_in = m.stem_channels
        for i, (c, n) in enumerate(zip(m.stage_channels, m.stage_blocks)):
            blocks = [BasicBlock(c_in, c, 1 if i == 0 else 2, m.norm_groups)]
            blocks += [BasicBlock(c, c, 1, m.norm_groups) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            c_in = c
        self.stages = nn.Sequential(*stages)
        # 1x1 projection of every grid cell to the token width D.
        self.proj = nn.Conv2d(c_in, m.d_model, 1)
        for mod in self.modules():
            if isinstance(mod, nn.Conv2d):
                nn.init.kaiming_normal_(mod.weight, mode="fan_out", nonlinearity="relu")
                if mod.bias is not None:
                    nn.init.zeros_(mod.bias)

    fused_stem = False
    """Training only (``train.fused_stem``): the stem's GroupNorm + ReLU + max-pool as one op."""
    stem_kernel = False
    """With ``fused_stem``: that op through the C++ kernel (``train.fused_norm``), else
    ``fused.py``'s torch-ops version."""
    channels_last = False
    """Training only (``train.channels_last``): the float frames in channels-last layout."""

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        s = self.image_size
        x = frames.reshape(-1, s, s, 3)  # (F, h, w, 3): -1 keeps the frame count free
        x = x.permute(0, 3, 1, 2).to(torch.float32) * (1.0 / 127.5) - 1.0  # (F, 3, h, w)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        if self.fused_stem and self.training and not torch.onnx.is_in_onnx_export():
            conv, norm = self.stem[0], self.stem[1]
            if self.stem_kernel:  # reads the bf16 convolution output as it is
                x = stem_group_norm_relu_max_pool(conv(x), norm.num_groups, norm.weight, norm.bias, norm.eps)
            else:
                # The torch-ops op reads its input twice, and fp32 reads are faster there than
                # bf16 ones: under bf16 autocast the convolution runs in bf16, then one cast.
                x = group_norm_relu_max_pool(conv(x).float(), norm.num_groups, norm.weight, norm.bias, norm.eps)
        else:
            x = self.stem(x)
        x = self.proj(self.stages(x))  # (F, D, h/s, w/s)
        return x.flatten(2).transpose(1, 2)  # (F, N, D)


# --------------------------------------------------------------------------------------
# Attention pieces (written out so the export is MatMul/Softmax, no fused op)
# --------------------------------------------------------------------------------------


class MultiHeadAttention(nn.Module):
    """Scaled dot-product multi-head attention with separate q/k/v/out projections."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads, self.d, self.head_dim = heads, d, d // heads
        self.q = nn.Linear(d, d)
        self.k = nn.Linear(d, d)
        self.v = nn.Linear(d, d)
        self.out = nn.Linear(d, d)
        for lin in (self.q, self.k, self.v, self.out):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x: torch.Tensor, mem: torch.Tensor, mask: torch.Tensor | None = None):
        # x (B, Tq, D), mem (B, Tk, D), mask (Tq, Tk) additive (0 or -inf-like)
        b, tq, _ = x.shape
        tk = mem.shape[1]
        d, hd = self.d, self.head_dim  # Python ints: constants in the exported graph
        q = self.q(x).reshape(b, tq, self.heads, hd).transpose(1, 2)  # (B, h, Tq, hd)
        k = self.k(mem).reshape(b, tk, self.heads, hd).transpose(1, 2)
        v = self.v(mem).reshape(b, tk, self.heads, hd).transpose(1, 2)
        att = (q @ k.transpose(-1, -2)) * (1.0 / math.sqrt(hd))  # (B, h, Tq, Tk)
        if mask is not None:
            att = att + mask
        y = att.softmax(-1) @ v  # (B, h, Tq, hd)
        return self.out(y.transpose(1, 2).reshape(b, tq, d))


class DualPathFusion(nn.Module):
    """Dual-Path Cross-Modal Fusion (paper 4.2.1), exactly as written there.

    F_attn      = MHSA(concat[F_rgb, F_dep])            over the 2N tokens of a frame
    F_attn-mean = (F_attn[:N] + F_attn[N:]) / 2          per-token mean of the two halves
    F_avg       = (F_rgb + F_dep) / 2                    token-wise average of the inputs
    F_spa^T     = (F_attn-mean + F_avg) / 2
    Shapes: F_rgb, F_dep, F_spa^T are all [F, N, D].
    """

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.attn = MultiHeadAttention(d, heads)

    def forward(self, f_rgb: torch.Tensor, f_dep: torch.Tensor) -> torch.Tensor:
        n = f_rgb.shape[1]
        cat = torch.cat([f_rgb, f_dep], dim=1)  # (F, 2N, D)
        f_attn = self.attn(cat, cat)
        f_attn_mean = 0.5 * (f_attn[:, :n] + f_attn[:, n:])
        f_avg = 0.5 * (f_rgb + f_dep)
        return 0.5 * (f_attn_mean + f_avg)


# --------------------------------------------------------------------------------------
# Temporal decoder (paper 4.2.2) and policy head (4.2.3)
# --------------------------------------------------------------------------------------


class DecoderBlock(nn.Module):
    """Pre-norm decoder block: masked self-attention, cross-attention, feed-forward."""

    def __init__(self, m: ModelConfig):
        super().__init__()
        d = m.d_model
        self.norm_sa = nn.LayerNorm(d)
        self.self_attn = MultiHeadAttention(d, m.decoder_heads)
        self.norm_ca = nn.LayerNorm(d)
        self.cross_attn = MultiHeadAttention(d, m.decoder_heads)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, m.ff_dim), nn.GELU(), nn.Linear(m.ff_dim, d))
        self.drop = nn.Dropout(m.dropout)
        for lin in (self.ff[0], self.ff[2]):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x, mem, self_mask, mem_mask):
        h = self.norm_sa(x)
        x = x + self.drop(self.self_attn(h, h, self_mask))
        x = x + self.drop(self.cross_attn(self.norm_ca(x), mem, mem_mask))
        return x + self.drop(self.ff(self.norm_ff(x)))


NEG = -1e9  # additive mask value: finite, so a softmax never sees inf - inf


class TemporalDecoder(nn.Module):
    """Causal Transformer decoder over [language, spatial, action] tokens.

    Sequence (T = 1 + 2H positions): [lang, s_1, a_1, s_2, a_2, ..., s_H, a_H], where s_t
    is the mean of frame t's spatial tokens and a_t a learnable action token. Masked
    self-attention is causal over this order. Cross-attention reads the memory
    [lang, all N tokens of frame 1, ..., of frame H]; a position of step k sees the
    language token and frames 1..k only, so nothing attends to the future.

    Returns F_tem [B, H, D] (outputs at the s_t positions, the features L_TD aligns) and
    the action feature of the last step [B, D].
    """

    def __init__(self, m: ModelConfig):
        super().__init__()
        d, h, n = m.d_model, m.history, m.tokens_per_frame
        self.history, self.tokens = h, n
        self.lang_proj = nn.Linear(m.lang_dim, d)
        self.action_tokens = nn.Parameter(torch.randn(h, d) * 0.02)
        self.seq_pos = nn.Parameter(torch.randn(1 + 2 * h, d) * 0.02)
        self.frame_pos = nn.Parameter(torch.randn(h, 1, d) * 0.02)
        self.patch_pos = nn.Parameter(torch.randn(1, n, d) * 0.02)
        self.blocks = nn.ModuleList(DecoderBlock(m) for _ in range(m.decoder_layers))
        self.norm = nn.LayerNorm(d)
        nn.init.xavier_uniform_(self.lang_proj.weight)
        nn.init.zeros_(self.lang_proj.bias)
        self.register_buffer("self_mask", self._self_mask(h), persistent=False)
        self.register_buffer("mem_mask", self._mem_mask(h, n), persistent=False)

    @staticmethod
    def _step_of_position(h: int) -> torch.Tensor:
        # position 0 (language) is step 0; s_k and a_k are step k (1-based).
        return torch.tensor([0] + [k for k in range(1, h + 1) for _ in range(2)])

    @classmethod
    def _self_mask(cls, h: int) -> torch.Tensor:
        t = 1 + 2 * h
        allowed = torch.ones(t, t).tril().bool()
        return torch.where(allowed, 0.0, NEG)

    @classmethod
    def _mem_mask(cls, h: int, n: int) -> torch.Tensor:
        step = cls._step_of_position(h)  # (T,)
        mem_step = torch.tensor([0] + [k for k in range(1, h + 1) for _ in range(n)])  # (1+H*N,)
        allowed = mem_step[None, :] <= step[:, None]
        return torch.where(allowed, 0.0, NEG)

    def forward(self, tokens: torch.Tensor, instruction: torch.Tensor):
        # tokens (B*H, N, D) frame-major; instruction (B, 384)
        h, n = self.history, self.tokens
        d = tokens.shape[-1]
        frames = tokens.reshape(-1, h, n, d)  # (B, H, N, D)
        b = frames.shape[0]
        lang = self.lang_proj(instruction).unsqueeze(1)  # (B, 1, D)
        spatial = frames.mean(dim=2)  # (B, H, D)
        act = self.action_tokens.unsqueeze(0).expand(b, h, d)  # (B, H, D)
        seq = torch.stack([spatial, act], dim=2).reshape(b, 2 * h, d)  # s1 a1 s2 a2 ...
        seq = torch.cat([lang, seq], dim=1) + self.seq_pos  # (B, T, D)
        mem = (frames + self.frame_pos + self.patch_pos).reshape(b, h * n, d)
        mem = torch.cat([lang, mem], dim=1)  # (B, 1+H*N, D)
        x = seq
        for blk in self.blocks:
            x = blk(x, mem, self.self_mask, self.mem_mask)
        x = self.norm(x)
        f_tem = x[:, 1::2]  # (B, H, D): the s_t positions
        f_act = x[:, -1]  # (B, D): a_H, the current step's action feature
        return f_tem, f_act


def head_mlp(m: ModelConfig, out: int) -> nn.Sequential:
    """The policy head's MLP: M = head_layers linear layers (GELU between), d_model -> out."""
    layers: list[nn.Module] = []
    d_in = m.d_model
    for _ in range(m.head_layers - 1):
        layers += [nn.Linear(d_in, m.head_hidden), nn.GELU()]
        d_in = m.head_hidden
    layers.append(nn.Linear(d_in, out))
    return nn.Sequential(*layers)


class GaussianHead(nn.Module):
    """MLP with M linear layers -> diagonal Gaussian (mean, std = min_std + softplus)."""

    def __init__(self, m: ModelConfig):
        super().__init__()
        self.mlp = head_mlp(m, 2 * m.action_dim)
        self.action_dim = m.action_dim
        self.min_std = m.min_std

    def forward(self, f_act: torch.Tensor):
        out = self.mlp(f_act)  # (B, 2A)
        mean, raw = out[:, : self.action_dim], out[:, self.action_dim :]
        return mean, self.min_std + F.softplus(raw)


class DiscreteHead(nn.Module):
    """RT-1-style head: the MLP -> per-dimension logits over ``action_bins`` bins.

    The bins are uniform over each dimension's bounds in the normalised action space
    (``centres``, a buffer set from the data by :meth:`set_action_range`; the default
    [-1, 1] until then). Deployed outputs keep the Gaussian head's contract: ``mean`` is the
    centre of the most likely bin (RT-1's argmax, written as a max-mask so the ONNX graph
    has only ReduceMax/Equal/ReduceSum), ``std`` the categorical's standard deviation about
    its expectation (+ min_std). Training uses ``logits`` (cross-entropy).
    """

    def __init__(self, m: ModelConfig):
        super().__init__()
        self.mlp = head_mlp(m, m.action_dim * m.action_bins)
        self.action_dim, self.bins, self.min_std = m.action_dim, m.action_bins, m.min_std
        self.register_buffer("centres", torch.linspace(-1.0, 1.0, m.action_bins).repeat(m.action_dim, 1))

    @torch.no_grad()
    def set_action_range(self, low, high) -> None:
        """Bins from ``low`` to ``high`` per dimension (normalised action space)."""
        low = torch.as_tensor(low, dtype=torch.float32).reshape(-1, 1)
        high = torch.as_tensor(high, dtype=torch.float32).reshape(-1, 1)
        t = torch.linspace(0.0, 1.0, self.bins).reshape(1, -1)
        self.centres.copy_(low + (high - low) * t)

    def forward(self, f_act: torch.Tensor):
        logits = self.mlp(f_act).reshape(-1, self.action_dim, self.bins)  # (B, A, K)
        p = logits.softmax(-1)
        expect = (p * self.centres).sum(-1, keepdim=True)
        std = ((p * (self.centres - expect).pow(2)).sum(-1) + 1e-12).sqrt() + self.min_std
        top = (logits == logits.amax(-1, keepdim=True)).to(logits.dtype)
        mode = (top * self.centres).sum(-1) / top.sum(-1)
        return mode, std, logits


# --------------------------------------------------------------------------------------
# The whole policy
# --------------------------------------------------------------------------------------


TEACHER_SEED_OFFSET = 7_919  # seed of the teacher-only fusion: the run's seed + this


class MonoLift(nn.Module):
    """Encoder, fusion (teacher variants only), decoder and head, shared by both paths."""

    def __init__(self, cfg: Config):
        super().__init__()
        m = cfg.model
        self.cfg = cfg
        self.encoder = SpatialEncoder(m)
        self.add_module("fusion", None)  # its place in the state_dict's order; built last (below)
        self.decoder = TemporalDecoder(m)
        self.head = DiscreteHead(m) if m.head == "discrete" else GaussianHead(m)
        if cfg.loss.has_teacher:
            # The teacher-only fusion draws from a generator of its own, and the global one is
            # left as it was: for one seed, every variant starts with the same encoder,
            # decoder and head weights (RGB-only, TriKD, RGB+Depth pair exactly).
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(torch.initial_seed() + TEACHER_SEED_OFFSET)
                self.fusion = DualPathFusion(m.d_model, m.fusion_heads)

    def student(self, rgb: torch.Tensor, instruction: torch.Tensor) -> dict[str, torch.Tensor]:
        f_spa = self.encoder(rgb)  # (B*H, N, D)
        return self._tail(f_spa, instruction)

    def teacher(self, rgb, depth_heatmap, instruction, f_rgb: torch.Tensor | None = None):
        """Teacher path. ``f_rgb`` reuses E(rgb) already computed for the student path (the
        export does; training goes through :meth:`encode` and :meth:`from_tokens`)."""
        if self.fusion is None:
            raise RuntimeError("this variant (rgb-only) has no teacher")
        if f_rgb is None:
            f_rgb = self.encoder(rgb)
        f_dep = self.encoder(depth_heatmap)
        f_spa = self.fusion(f_rgb, f_dep)
        return self._tail(f_spa, instruction)

    def _tail(self, f_spa, instruction):
        f_tem, f_act = self.decoder(f_spa, instruction)
        out = self.head(f_act)
        res = {"spa": f_spa, "tem": f_tem, "mean": out[0], "std": out[1]}
        if len(out) == 3:
            # the discrete head's (B, A, K) bin logits and its (A, K) bin centres
            res["logits"], res["centres"] = out[2], self.head.centres
        return res

    one_encoder_call = False
    """Training only (``train.one_encoder_call``): TriKD's RGB frames and heatmaps through
    the encoder in one call."""

    def encode(self, rgb, depth_heatmap):
        """(f_rgb, f_dep): spatial tokens [B*H, N, D] of the frames and, for the variants with
        a teacher, of the heatmaps (else None). The encoder's weights are shared."""
        if not self.cfg.loss.has_teacher:
            return self.encoder(rgb), None
        if self.one_encoder_call:
            return self.encoder(torch.cat([rgb, depth_heatmap], 0)).chunk(2, 0)  # RGB frames, then heatmaps
        return self.encoder(rgb), self.encoder(depth_heatmap)

    def from_tokens(self, f_rgb, f_dep, instruction):
        """Both paths from the encoder's tokens (:meth:`encode`): fusion, decoder, head."""
        out: dict[str, dict[str, torch.Tensor]] = {}
        if self.cfg.loss.has_student:
            out["student"] = self._tail(f_rgb, instruction)
        if self.cfg.loss.has_teacher:
            out["teacher"] = self._tail(self.fusion(f_rgb, f_dep), instruction)
        return out

    def forward(self, rgb, depth_heatmap, instruction):
        """Both paths as the variant needs them: {"student": {...}, "teacher": {...}}."""
        return self.from_tokens(*self.encode(rgb, depth_heatmap), instruction)


def parameter_breakdown(model: MonoLift) -> dict[str, int]:
    """Parameters per module. ``deployed_student`` is what monolift-run executes: encoder,
    decoder and head (the language model is not counted; its embeddings ship in the
    manifest). ``teacher_only`` is the fusion attention, which the compiler strips."""

    def count(mod):
        return 0 if mod is None else sum(p.numel() for p in mod.parameters())

    enc = model.encoder
    parts = {
        "encoder.stem": count(enc.stem),
        **{f"encoder.stage{i + 1}": count(s) for i, s in enumerate(enc.stages)},
        "encoder.proj": count(enc.proj),
        "decoder.embeddings": count(model.decoder.lang_proj)
        + sum(
            p.numel()
            for p in (
                model.decoder.action_tokens,
                model.decoder.seq_pos,
                model.decoder.frame_pos,
                model.decoder.patch_pos,
            )
        ),
        **{f"decoder.block{i + 1}": count(b) for i, b in enumerate(model.decoder.blocks)},
        "decoder.norm": count(model.decoder.norm),
        "head": count(model.head),
    }
    parts["deployed_student"] = count(enc) + count(model.decoder) + count(model.head)
    parts["teacher_only"] = count(model.fusion)
    parts["total"] = count(model)
    return parts


def format_breakdown(parts: dict[str, int]) -> str:
    lines = [f"  {k:<22} {v:>11,}  ({v / 1e6:.3f}M)" for k, v in parts.items()]
    return "\n".join(lines)
