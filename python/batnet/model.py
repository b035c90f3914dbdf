"""BatNet (Zhang et al., "Perceiving like a Bat", Biomimetics 2023, section 4) in PyTorch.

Layout (paper Fig. 8, Table 1; channel lists are per segment, `high/low` for the two branches):

    stem (two 3x3 stride-2 convs)                    1/4
    segment 1: residual blocks, c1                   1/4
    segment 2: residual blocks, c2                   1/8
    segment 3: dual-resolution split, stepped:
        low  branch: residual blocks, c3l            1/16
        high branch: x2 + up(compress(low)), c3h     1/8
    segment 4: BatNet block  (high c4h at 1/8, low c4l at 1/32)
    segment 5: BatNet block  (high c5h at 1/8, low c5l at 1/32), no step down after it
    DAPPM on the low branch, upsampled to 1/8, fused with the high branch (concat)
    head: 3x3 conv + 1x1 conv at 1/8, bilinear upsampling to the input size

A BatNet block (Fig. 7) updates the low-resolution branch first: neuro-like attention
(NLA, Eq. 7) then a 3x3 convolutional FFN without channel expansion. The high-resolution
branch receives the compressed low branch, then dual-resolution attention (DRA, Eq. 8) whose
keys and values are made from the new low-resolution output (psi: pooling to S tokens, 1x1
convolution, permutation into rows), then its own convolutional FFN. Finally the high
branch is fed back down into the low branch for the next block (the stepped layout).

The Table 2 ablation is reachable through `BatNetConfig`: `attention` selects the
low-resolution attention (multi-head self-attention Eqs. 3-4, multi-head external attention
Eqs. 5-6, or NLA Eq. 7), `dra=False` makes the high-resolution branch use that same
attention instead of DRA, and `ffn="fc"` swaps the convolutional FFN for the transformer's
two fully connected layers with 4x expansion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

# ImageNet statistics. Baked into the network (see `BatNet.forward`) so that exported models
# take plain RGB in [0, 1] and no consumer has to know them.
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)

ATTENTIONS = ("sa", "mhea", "nla")
FFNS = ("conv", "fc")


@dataclass(frozen=True)
class BatNetConfig:
    """One network configuration. Defaults are BatNet-tiny with every module of the paper."""

    # Table 1: segment channels; the last three are (high, low).
    channels: tuple = (32, 64, (64, 128), (64, 256), (64, 256))
    # Residual blocks per segment 1..3 (the "basic residual modules").
    blocks: tuple = (2, 2, 2)
    # DAPPM inner channels.
    spp_channels: int = 128
    num_classes: int = 11
    # Paper section 4.1.3: S = 64 memory rows per group, H groups (S_n = S x H).
    memory_rows: int = 64
    heads: int = 8
    # DRA keys/values: the low branch pooled to a grid of this side (S = 8 x 8 = 64 rows).
    dra_grid: int = 8
    attention: str = "nla"
    dra: bool = True
    ffn: str = "conv"
    # Training-only auxiliary head on the segment-3 high branch (deep supervision, as in
    # DDRNet/RTFormer; not in the paper's text). Never exported.
    aux_head: bool = True

    def validate(self) -> None:
        if self.attention not in ATTENTIONS:
            raise ValueError(f"attention must be one of {ATTENTIONS}, got {self.attention!r}")
        if self.ffn not in FFNS:
            raise ValueError(f"ffn must be one of {FFNS}, got {self.ffn!r}")
        if not (self.num_classes >= 1 and self.memory_rows >= 1 and self.heads >= 1):
            raise ValueError("num_classes, memory_rows and heads must be positive")
        for _, low in self.channels[2:]:
            if low % self.heads != 0:
                raise ValueError(f"low-branch channels {low} not divisible by heads {self.heads}")


CONFIGS = {
    "batnet": BatNetConfig(channels=(64, 128, (128, 256), (128, 512), (128, 512))),
    "batnet-tiny": BatNetConfig(),
}

# Table 2 rows (all on BatNet-tiny): name -> overrides.
ABLATIONS = {
    "sa": dict(attention="sa", dra=False, ffn="conv"),
    "mhea": dict(attention="mhea", dra=False, ffn="conv"),
    "nla": dict(attention="nla", dra=False, ffn="conv"),
    "nla-dra-fcffn": dict(attention="nla", dra=True, ffn="fc"),
    "nla-dra": dict(attention="nla", dra=True, ffn="conv"),
}


def make_config(name: str, ablation: str | None = None, **overrides) -> BatNetConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown model {name!r}; known: {sorted(CONFIGS)}")
    cfg = CONFIGS[name]
    if ablation is not None:
        if ablation not in ABLATIONS:
            raise ValueError(f"unknown ablation {ablation!r}; known: {sorted(ABLATIONS)}")
        cfg = replace(cfg, **ABLATIONS[ablation])
    cfg = replace(cfg, **overrides)
    cfg.validate()
    return cfg


def bn(c: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c)


def bn_relu_conv(cin: int, cout: int, k: int = 1, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        bn(cin), nn.ReLU(), nn.Conv2d(cin, cout, k, stride, k // 2, bias=False)
    )


class ResidualBlock(nn.Module):
    """3x3-3x3 residual block; a 1x1 projection on the shortcut when the shape changes."""

    def __init__(self, cin: int, cout: int, stride: int = 1, last_relu: bool = True):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = bn(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = bn(cout)
        self.shortcut = None
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), bn(cout))
        self.last_relu = last_relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        out = out + (x if self.shortcut is None else self.shortcut(x))
        return F.relu(out) if self.last_relu else out


def residual_segment(cin: int, cout: int, n: int, stride: int) -> nn.Sequential:
    # The last block leaves its output pre-activation: the branches add into it.
    layers = [ResidualBlock(cin, cout, stride, last_relu=n > 1)]
    layers += [ResidualBlock(cout, cout, 1, last_relu=i < n - 1) for i in range(1, n)]
    return nn.Sequential(*layers)


# ----------------------------------------------------------------------------- attention
class NeuroLikeAttention(nn.Module):
    """Eq. 7: GroupedNorm(Q K_n^T) V_n, one head, K_n and V_n external memories of S x H rows.

    GroupedNorm is the double normalization of external attention (softmax over the pixels,
    then l1 over the memory rows) applied to each of the H groups of S rows separately.
    The query is the (batch-normalized) input itself. `stride` subsamples the query when the
    branch halves its resolution (segment 3 to 4 of the low branch).
    """

    def __init__(self, cin: int, cout: int, rows: int, groups: int, stride: int = 1):
        super().__init__()
        self.norm = bn(cin)
        self.rows, self.groups, self.stride = rows * groups, groups, stride
        self.k = nn.Parameter(torch.randn(self.rows, cin, 1, 1) * 1e-3)
        self.v = nn.Parameter(torch.randn(cout, self.rows, 1, 1) * 1e-3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.conv2d(self.norm(x), self.k, stride=self.stride)
        h, w = x.shape[2], x.shape[3]
        a = x.reshape(-1, self.groups, self.rows // self.groups, h * w)
        a = a.softmax(dim=3)
        a = a / (a.sum(dim=2, keepdim=True) + 1e-6)
        return F.conv2d(a.reshape(-1, self.rows, h, w), self.v)


class MultiHeadExternalAttention(nn.Module):
    """Eqs. 5-6: H heads of d' = d/H channels share K'_e, V'_e in R^{S x d'}; DualNorm per
    head; the heads are concatenated and projected by W^O."""

    def __init__(self, cin: int, cout: int, rows: int, heads: int, stride: int = 1):
        super().__init__()
        self.norm = bn(cin)
        self.heads, self.stride = heads, stride
        self.q = nn.Conv2d(cin, cin, 1, stride, bias=False)
        self.k = nn.Parameter(torch.randn(rows, cin // heads) * 1e-3)
        self.v = nn.Parameter(torch.randn(rows, cin // heads) * 1e-3)
        self.proj = nn.Conv2d(cin, cout, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q = self.q(self.norm(x))
        c, h, w = q.shape[1], q.shape[2], q.shape[3]
        q = q.reshape(-1, self.heads, c // self.heads, h * w).transpose(2, 3)  # B H N d'
        a = q @ self.k.t()  # B H N S
        a = a.softmax(dim=2)
        a = a / (a.sum(dim=3, keepdim=True) + 1e-6)
        out = (a @ self.v).transpose(2, 3).reshape(-1, c, h, w)
        return self.proj(out)


class MultiHeadSelfAttention(nn.Module):
    """Eqs. 3-4: softmax(Q K^T / sqrt(d_k)) V over all pixels, H heads, output projection."""

    def __init__(self, cin: int, cout: int, heads: int, stride: int = 1):
        super().__init__()
        self.norm = bn(cin)
        self.heads = heads
        self.qkv = nn.Conv2d(cin, 3 * cin, 1, stride, bias=False)
        self.proj = nn.Conv2d(cin, cout, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        qkv = self.qkv(self.norm(x))
        c3, h, w = qkv.shape[1], qkv.shape[2], qkv.shape[3]
        c = c3 // 3
        qkv = qkv.reshape(-1, 3, self.heads, c // self.heads, h * w).transpose(3, 4)
        q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]
        out = F.scaled_dot_product_attention(q, k, v)  # B H N d'
        return self.proj(out.transpose(2, 3).reshape(-1, c, h, w))


def adaptive_max_pool(x: torch.Tensor, grid: int) -> torch.Tensor:
    """`F.adaptive_max_pool2d(x, grid)` written as slices, so that it exports to ONNX for any
    fixed input size (the exporter only handles evenly divisible sizes)."""
    h, w = int(x.shape[2]), int(x.shape[3])
    if h % grid == 0 and w % grid == 0:
        return F.max_pool2d(x, (h // grid, w // grid))

    def bins(n: int):
        return [(i * n // grid, -(-(i + 1) * n // grid)) for i in range(grid)]

    rows = torch.cat([x[:, :, a:b].amax(dim=2, keepdim=True) for a, b in bins(h)], dim=2)
    return torch.cat([rows[:, :, :, a:b].amax(dim=3, keepdim=True) for a, b in bins(w)], dim=3)


class DualResolutionAttention(nn.Module):
    """Eq. 8: softmax(Q_d K_d^T / sqrt(d_q)) V_d with K_d, V_d = psi(low-branch output).

    psi: batch norm, adaptive max pooling of the low branch to a `grid` x `grid` grid
    (S = grid^2 rows), a 1x1 convolution to 2 d channels, and the permutation of the result
    into S rows of K_d and of V_d. Single head; the query is the normalized high branch."""

    def __init__(self, c_high: int, c_low: int, grid: int):
        super().__init__()
        self.norm = bn(c_high)
        self.kv_norm = bn(c_low)
        self.kv = nn.Conv2d(c_low, 2 * c_high, 1, bias=False)
        self.grid = grid
        self.scale = 1.0 / math.sqrt(c_high)

    def forward(self, x: torch.Tensor, low: torch.Tensor) -> torch.Tensor:
        q = self.norm(x)
        c, h, w = q.shape[1], q.shape[2], q.shape[3]
        kv = self.kv(adaptive_max_pool(self.kv_norm(low), self.grid))
        kv = kv.reshape(-1, 2, c, self.grid * self.grid)
        k, v = kv[:, 0], kv[:, 1]  # B d S
        q = q.reshape(-1, c, h * w).transpose(1, 2)  # B N d
        a = (q @ k * self.scale).softmax(dim=2)  # B N S
        return (a @ v.transpose(1, 2)).transpose(1, 2).reshape(-1, c, h, w)


def make_attention(cfg: BatNetConfig, cin: int, cout: int, stride: int) -> nn.Module:
    if cfg.attention == "nla":
        return NeuroLikeAttention(cin, cout, cfg.memory_rows, cfg.heads, stride)
    if cfg.attention == "mhea":
        return MultiHeadExternalAttention(cin, cout, cfg.memory_rows, cfg.heads, stride)
    return MultiHeadSelfAttention(cin, cout, cfg.heads, stride)


class ConvFFN(nn.Module):
    """The BatNet block's feed-forward part: 3x3 convolutions without channel expansion."""

    def __init__(self, c: int):
        super().__init__()
        self.net = nn.Sequential(
            bn(c), nn.Conv2d(c, c, 3, 1, 1), nn.GELU(), nn.Conv2d(c, c, 3, 1, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class FcFFN(nn.Module):
    """The transformer's FFN (ablation): two fully connected layers, 4x expansion."""

    EXPANSION = 4

    def __init__(self, c: int):
        super().__init__()
        hidden = self.EXPANSION * c
        self.net = nn.Sequential(bn(c), nn.Conv2d(c, hidden, 1), nn.GELU(), nn.Conv2d(hidden, c, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class BatNetBlock(nn.Module):
    """Fig. 7: low branch (attention + FFN), then the high branch fed by it, stepped."""

    def __init__(self, cfg: BatNetConfig, cin: tuple, cout: tuple, feed_down: bool):
        super().__init__()
        (hin, lin), (hout, lout) = cin, cout
        if hin != hout:
            raise ValueError("the high-resolution branch keeps its channels in BatNet blocks")
        stride_l = 2 if lin != lout else 1
        self.low_shortcut = bn_relu_conv(lin, lout, 1, stride_l) if stride_l != 1 else None
        self.attn_l = make_attention(cfg, lin, lout, stride_l)
        self.ffn_l = ConvFFN(lout) if cfg.ffn == "conv" else FcFFN(lout)
        self.compress = bn_relu_conv(lout, hout, 1)
        self.dra = cfg.dra
        self.attn_h = (
            DualResolutionAttention(hout, lout, cfg.dra_grid)
            if cfg.dra
            else make_attention(cfg, hout, hout, 1)
        )
        self.ffn_h = ConvFFN(hout) if cfg.ffn == "conv" else FcFFN(hout)
        # The step of the stepped layout: the high branch (1/8) fed down into the low branch
        # (1/32) by two stride-2 3x3 convolutions, for the next block. The last block has no
        # next block; its low branch goes to DAPPM as it is.
        self.down = (
            nn.Sequential(bn_relu_conv(hout, lout // 2, 3, 2), bn_relu_conv(lout // 2, lout, 3, 2))
            if feed_down
            else None
        )

    def forward(self, x_h: torch.Tensor, x_l: torch.Tensor):
        res = x_l if self.low_shortcut is None else self.low_shortcut(x_l)
        x_l = res + self.attn_l(x_l)
        x_l = x_l + self.ffn_l(x_l)

        x_h = x_h + F.interpolate(self.compress(x_l), size=x_h.shape[2:], mode="bilinear")
        x_h = x_h + (self.attn_h(x_h, x_l) if self.dra else self.attn_h(x_h))
        x_h = x_h + self.ffn_h(x_h)

        if self.down is None:
            return x_h, x_l
        down = self.down(x_h)
        if down.shape[2:] != x_l.shape[2:]:
            down = F.interpolate(down, size=x_l.shape[2:], mode="bilinear")
        return x_h, x_l + down


class DAPPM(nn.Module):
    """Deep aggregation pyramid pooling (DDRNet): pooled scales added hierarchically."""

    def __init__(self, cin: int, inner: int, cout: int):
        super().__init__()
        self.scale0 = bn_relu_conv(cin, inner)
        self.pools = nn.ModuleList(
            [
                nn.AvgPool2d(5, 2, 2, count_include_pad=True),
                nn.AvgPool2d(9, 4, 4, count_include_pad=True),
                nn.AvgPool2d(17, 8, 8, count_include_pad=True),
                nn.AdaptiveAvgPool2d(1),
            ]
        )
        self.scales = nn.ModuleList([bn_relu_conv(cin, inner) for _ in range(4)])
        self.process = nn.ModuleList([bn_relu_conv(inner, inner, 3) for _ in range(4)])
        self.compression = bn_relu_conv(5 * inner, cout)
        self.shortcut = bn_relu_conv(cin, cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[2:]
        outs = [self.scale0(x)]
        for pool, scale, process in zip(self.pools, self.scales, self.process):
            up = F.interpolate(scale(pool(x)), size=size, mode="bilinear")
            outs.append(process(up + outs[-1]))
        return self.compression(torch.cat(outs, dim=1)) + self.shortcut(x)


class SegHead(nn.Module):
    """A 3x3 convolution keeping the channel count, then a 1x1 classifier."""

    def __init__(self, cin: int, num_classes: int):
        super().__init__()
        self.conv = bn_relu_conv(cin, cin, 3)
        self.cls = nn.Sequential(bn(cin), nn.ReLU(), nn.Conv2d(cin, num_classes, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.cls(self.conv(x))


class BatNet(nn.Module):
    def __init__(self, cfg: BatNetConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        c1, c2, (h3, l3), (h4, l4), (h5, l5) = cfg.channels
        n1, n2, n3 = cfg.blocks
        self.register_buffer("mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(RGB_STD).view(1, 3, 1, 1), persistent=False)
        self.stem = nn.Sequential(
            nn.Conv2d(3, c1, 3, 2, 1, bias=False), bn(c1), nn.ReLU(),
            nn.Conv2d(c1, c1, 3, 2, 1, bias=False), bn(c1), nn.ReLU(),
        )
        self.seg1 = residual_segment(c1, c1, n1, 1)
        self.seg2 = residual_segment(c1, c2, n2, 2)
        self.seg3_low = residual_segment(c2, l3, n3, 2)
        self.seg3_compress = bn_relu_conv(l3, c2, 1)
        self.seg3_high = residual_segment(c2, h3, 1, 1)
        self.seg4 = BatNetBlock(cfg, (h3, l3), (h4, l4), feed_down=True)
        self.seg5 = BatNetBlock(cfg, (h4, l4), (h5, l5), feed_down=False)
        self.dappm = DAPPM(l5, cfg.spp_channels, h5)
        self.head = SegHead(2 * h5, cfg.num_classes)
        self.aux = SegHead(h3, cfg.num_classes) if cfg.aux_head else None
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, rgb: torch.Tensor, with_aux: bool = False):
        """`rgb`: B x 3 x H x W, RGB in [0, 1]. Returns logits at the input size (and the
        auxiliary logits when `with_aux`)."""
        size = rgb.shape[2:]
        x = (rgb - self.mean) / self.std
        x1 = self.seg1(self.stem(x))  # 1/4
        x2 = self.seg2(F.relu(x1))  # 1/8
        x3_l = self.seg3_low(F.relu(x2))  # 1/16
        x3_h = x2 + F.interpolate(self.seg3_compress(x3_l), size=x2.shape[2:], mode="bilinear")
        x3_h = self.seg3_high(F.relu(x3_h))  # 1/8
        x4_h, x4_l = self.seg4(F.relu(x3_h), F.relu(x3_l))  # 1/8, 1/32
        x5_h, x5_l = self.seg5(F.relu(x4_h), F.relu(x4_l))  # 1/8, 1/32
        ctx = F.interpolate(self.dappm(x5_l), size=x5_h.shape[2:], mode="bilinear")
        logits = self.head(torch.cat([x5_h, ctx], dim=1))
        logits = F.interpolate(logits, size=size, mode="bilinear")
        if with_aux and self.aux is not None:
            aux = F.interpolate(self.aux(x3_h), size=size, mode="bilinear")
            return logits, aux
        return logits


def count_parameters(model: nn.Module, inference_only: bool = True) -> int:
    """Learnable parameters; `inference_only` leaves out the training-only auxiliary head."""
    total = 0
    for name, p in model.named_parameters():
        if inference_only and name.startswith("aux."):
            continue
        total += p.numel()
    return total


PAPER_PARAMS = {"batnet": 17.1e6, "batnet-tiny": 4.9e6}


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description="Print BatNet parameter counts (Table 1, Table 2).")
    ap.add_argument("--forward", action="store_true", help="also run a 360x480 forward pass")
    args = ap.parse_args()
    for name in CONFIGS:
        model = BatNet(make_config(name))
        n = count_parameters(model)
        ref = PAPER_PARAMS[name]
        print(f"{name:12s} {n / 1e6:6.2f} M  (paper {ref / 1e6:.1f} M, {100 * (n - ref) / ref:+.1f}%)")
    for abl in ABLATIONS:
        model = BatNet(make_config("batnet-tiny", abl))
        print(f"  tiny/{abl:14s} {count_parameters(model) / 1e6:6.2f} M")
        if args.forward:
            model.eval()
            with torch.no_grad():
                out = model(torch.rand(1, 3, 360, 480))
            print(f"    forward -> {tuple(out.shape)}")


if __name__ == "__main__":
    main()
