"""Training-only fused ops: the same maths as the plain modules, fewer passes over memory.

What this file holds: :func:`group_norm_relu_max_pool`, the encoder stem's
``MaxPool2d(3, 2, 1)(ReLU(GroupNorm(x)))`` as one autograd function. What it must not do:
change a parameter, a state_dict key or the exported graph — export and inference use the
plain modules (``model.SpatialEncoder`` picks this path only while training).

Why the stem: at 96x96 its GroupNorm, ReLU and max-pool run on the largest feature map of
the network (F x 32 x 48 x 48, 57 MB in fp32 for 192 frames) and took ~35% of a TriKD step,
all of it memory traffic (native GroupNorm, ReLU and pooling each read and write the whole map,
forward and backward, and each fresh output page-faults). The identity used here:

    y = relu(a * x + b) per (sample, channel), a = gamma * rstd, b = beta - mean * a

is monotone in x, non-decreasing where a >= 0 and non-increasing where a < 0, so

    max_pool(y) = relu(a * max_pool(x) + b)   (a >= 0)
    max_pool(y) = relu(a * min_pool(x) + b)   (a < 0)

and the window's arg-max of y is the arg-max (arg-min) of x wherever y > 0 there. The
forward pass then reads x twice (statistics, pooling) and writes only the pooled map; the
backward pass reads x once and writes dx once: the GroupNorm gradient is A * dy + B * x + C
per (sample, channel) with dy non-zero only at the pooled positions, and every sum it needs
is a sum over pooled values (sum dy * x = sum of dpool * pooled x).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

POOL = (3, 2, 1)  # kernel, stride, padding of the ResNet stem's max-pool


def _acc_dtype(x: torch.Tensor) -> torch.dtype:
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def _per_channel(t: torch.Tensor, per_group: int) -> torch.Tensor:
    """(n, G) -> (n, G * per_group): each group's value for each of its channels."""
    return t.repeat_interleave(per_group, dim=1)


def _stats(x: torch.Tensor, groups: int, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per (sample, group) mean and 1/sqrt(var + eps) (biased variance), in float32 (float64
    for float64 input). Per-channel sums of x and x^2 first (fast in either memory format,
    no float copy of a bf16 map), then per group: var = E[x^2] - mean^2."""
    n, c = x.shape[:2]
    acc = _acc_dtype(x)
    m = x[0].numel() // groups
    s1 = x.sum((2, 3), dtype=acc).reshape(n, groups, -1).sum(2)  # (n, G)
    s2 = torch.linalg.vector_norm(x, 2, dim=(2, 3), dtype=acc).square().reshape(n, groups, -1).sum(2)
    mean = s1 / m
    var = (s2 / m - mean.square()).clamp_min(0.0)
    return mean, torch.rsqrt(var + eps)


class _GroupNormReluMaxPool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, groups: int, eps: float):
        n, c, h, w = x.shape
        cg = c // groups
        acc = _acc_dtype(x)
        mean, rstd = _stats(x, groups, eps)  # (n, G)
        a = _per_channel(rstd, cg) * weight.to(acc)  # (n, c)
        b = bias.to(acc) - _per_channel(mean, cg) * a
        k, s, p = POOL
        sel, ind = F.max_pool2d(x, k, s, p, return_indices=True)  # (n, c, h2, w2)
        neg = a < 0
        if bool(neg.any()):
            ni, ci = neg.nonzero(as_tuple=True)
            pmin, imin = F.max_pool2d(-x[ni, ci].unsqueeze(1), k, s, p, return_indices=True)
            sel = sel.clone()
            ind = ind.clone()
            sel[ni, ci] = -pmin.squeeze(1)
            ind[ni, ci] = imin.squeeze(1)
        sel = sel.to(acc)
        z = sel * a[:, :, None, None] + b[:, :, None, None]  # GroupNorm output at the pooled points
        ctx.save_for_backward(x, weight, ind, sel, z, mean, rstd)
        ctx.groups = groups
        return z.clamp_min(0.0)

    @staticmethod
    def backward(ctx, dout):
        x, weight, ind, sel, z, mean, rstd = ctx.saved_tensors
        n, c, h, w = x.shape
        groups = ctx.groups
        cg = c // groups
        acc = sel.dtype
        dz = torch.where(z > 0, dout.to(acc), 0.0)  # (n, c, h2, w2): dL/d(GroupNorm output) at the pooled points
        sdy = dz.sum((2, 3))  # (n, c): sum over the map of dL/dy
        sdyx = (dz * sel).sum((2, 3))  # (n, c): sum of dL/dy * x
        mean_c, rstd_c = _per_channel(mean, cg), _per_channel(rstd, cg)
        sdyxh = (sdyx - mean_c * sdy) * rstd_c  # sum of dL/dy * x_hat
        wt = weight.to(acc)
        dweight = sdyxh.sum(0)
        dbias = sdy.sum(0)
        m = cg * h * w
        gs = (sdy * wt).reshape(n, groups, cg).sum(2)  # (n, G): sum over the group of gamma * dL/dy
        gsx = (sdyxh * wt).reshape(n, groups, cg).sum(2)  # ... of gamma * dL/dy * x_hat
        # dx = rstd*gamma*dy - rstd*gs/M - (x - mean)*rstd^2*gsx/M = A*dy + B*x + C
        coef_a = rstd_c * wt
        coef_b = _per_channel(-rstd.square() * gsx / m, cg)
        coef_c = _per_channel(-rstd * gs / m, cg) - coef_b * mean_c
        dx = torch.addcmul(coef_c.to(x.dtype)[:, :, None, None], x, coef_b.to(x.dtype)[:, :, None, None])
        # dy is A*dz at each window's arg-max; overlapping windows can pick one position twice.
        dx.flatten(2).scatter_add_(2, ind.flatten(2), (dz * coef_a[:, :, None, None]).to(x.dtype).flatten(2))
        return dx, dweight.to(weight.dtype), dbias.to(weight.dtype), None, None


def group_norm_relu_max_pool(
    x: torch.Tensor, groups: int, weight: torch.Tensor, bias: torch.Tensor, eps: float
) -> torch.Tensor:
    """``max_pool2d(relu(group_norm(x)), 3, 2, 1)``; x [n, c, h, w] (fp32, fp64 or bf16),
    weight and bias [c]. Returns [n, c, h', w'] in float32 (float64 for float64 input), as
    autocast's fp32 GroupNorm would."""
    return _GroupNormReluMaxPool.apply(x, weight, bias, groups, eps)
