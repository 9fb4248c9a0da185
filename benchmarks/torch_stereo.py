"""The stereo part of StereoDiffuer written in PyTorch, for `compare_pytorch.py` only.

Layer for layer the network of `stereodiff_jax.models` (feature extractor, three-scale
group-wise + concatenation volumes, the coarse-to-fine Gamma chain, soft-argmin), in NCHW /
NCDHW with PyTorch's own convolutions (optionally channels-last), so a speed ratio compares
the same FLOPs. Module names follow the Flax variable tree (`features.stem0.conv`, ...), so
`load_flax_variables` maps a JAX checkpoint onto it one to one and the two forwards can be
checked against each other (`compare_pytorch.py --check`).

torch is a benchmark extra (`pip install -e '.[benchmark]'`), never a dependency of the
package; nothing under stereodiff_jax imports this file.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch
import torch.nn as tnn
import torch.nn.functional as F


def _group_count(channels: int) -> int:  # stereodiff_jax.models.layers.group_count
    for g in (8, 4, 2):
        if channels % g == 0 and channels // g >= 4:
            return g
    return 1


class Norm(tnn.Module):
    """BatchNorm (momentum 0.1, eps 1e-5) or GroupNorm, as layers.Norm."""

    def __init__(self, kind: str, channels: int, dims: int):
        super().__init__()
        if kind == "batch":
            self.op = (tnn.BatchNorm2d if dims == 2 else tnn.BatchNorm3d)(channels, eps=1e-5,
                                                                            momentum=0.1)
        elif kind == "group":
            self.op = tnn.GroupNorm(_group_count(channels), channels, eps=1e-5)
        else:
            raise ValueError(f"norm must be 'batch' or 'group', got {kind!r}")

    def forward(self, x):
        return self.op(x)


class ConvBN2D(tnn.Module):
    def __init__(self, cin, cout, k=3, stride=1, dilation=1, relu=True, norm="batch"):
        super().__init__()
        pad = dilation * (k // 2)
        self.conv = tnn.Conv2d(cin, cout, k, stride, pad, dilation, bias=False)
        self.norm = Norm(norm, cout, 2)
        self.relu = relu

    def forward(self, x):
        x = self.norm(self.conv(x))
        return F.relu(x) if self.relu else x


class BasicBlock(tnn.Module):
    def __init__(self, cin, cout, stride, dilation, norm):
        super().__init__()
        self.conv1 = ConvBN2D(cin, cout, 3, stride, dilation, True, norm)
        self.conv2 = ConvBN2D(cout, cout, 3, 1, dilation, False, norm)
        self.downsample = (ConvBN2D(cin, cout, 1, stride, 1, False, norm)
                           if stride != 1 or cin != cout else None)

    def forward(self, x):
        y = self.conv2(self.conv1(x))
        return (x if self.downsample is None else self.downsample(x)) + y


class FeatureExtractor(tnn.Module):
    def __init__(self, cfg):
        super().__init__()
        s, ch, nb, n = cfg.stem_channels, cfg.channels, cfg.blocks, cfg.norm
        self.stem0 = ConvBN2D(3, s, 3, 2, norm=n)
        self.stem1 = ConvBN2D(s, s, 3, 1, norm=n)
        self.stem2 = ConvBN2D(s, s, 3, 1, norm=n)
        cin = s
        self.layers = []
        for li, (c, b, st, dil) in enumerate(zip(ch, nb, (1, 2, 1, 1), (1, 1, 1, 2))):
            blocks = []
            for bi in range(b):
                blk = BasicBlock(cin, c, st if bi == 0 else 1, dil, n)
                self.add_module(f"layer{li + 1}_{bi}", blk)
                blocks.append(blk)
                cin = c
            self.layers.append(blocks)
        g = ch[1] + ch[2] + ch[3]
        self.concat0 = ConvBN2D(g, cfg.concat_hidden, 3, 1, norm=n)
        self.concat1 = tnn.Conv2d(cfg.concat_hidden, cfg.concat_channels, 1, bias=False)

    def forward(self, x):
        x = self.stem2(self.stem1(self.stem0(x)))
        outs = []
        for blocks in self.layers:
            for blk in blocks:
                x = blk(x)
            outs.append(x)
        g = torch.cat(outs[1:], dim=1)
        return g, self.concat1(self.concat0(g))


class ConvBN3D(tnn.Module):
    def __init__(self, cin, cout, k=3, stride=1, relu=True, norm="batch"):
        super().__init__()
        self.conv = tnn.Conv3d(cin, cout, k, stride, k // 2, bias=False)
        self.norm = Norm(norm, cout, 3)
        self.relu = relu

    def forward(self, x):
        x = self.norm(self.conv(x))
        return F.relu(x) if self.relu else x


class Hourglass(tnn.Module):
    def __init__(self, c, norm):
        super().__init__()
        self.conv1 = ConvBN3D(c, 2 * c, 3, 2, norm=norm)
        self.conv2 = ConvBN3D(2 * c, 2 * c, 3, 1, norm=norm)
        self.conv3 = ConvBN3D(2 * c, 4 * c, 3, 2, norm=norm)
        self.conv4 = ConvBN3D(4 * c, 4 * c, 3, 1, norm=norm)
        # ConvTranspose3d(3, 2, 1, output_padding=1): layers.conv_transpose3d_s2's semantics.
        self.conv5 = tnn.ConvTranspose3d(4 * c, 2 * c, 3, 2, 1, output_padding=1, bias=False)
        self.conv5_norm = Norm(norm, 2 * c, 3)
        self.redir2 = ConvBN3D(2 * c, 2 * c, 1, relu=False, norm=norm)
        self.conv6 = tnn.ConvTranspose3d(2 * c, c, 3, 2, 1, output_padding=1, bias=False)
        self.conv6_norm = Norm(norm, c, 3)
        self.redir1 = ConvBN3D(c, c, 1, relu=False, norm=norm)

    def forward(self, x):
        b = self.conv2(self.conv1(x))
        e = self.conv4(self.conv3(b))
        f = F.relu(self.conv5_norm(self.conv5(e)) + self.redir2(b))
        return F.relu(self.conv6_norm(self.conv6(f)) + self.redir1(x))


class Gamma(tnn.Module):
    def __init__(self, cin, c, norm):
        super().__init__()
        self.pre0_0 = ConvBN3D(cin, c, norm=norm)
        self.pre0_1 = ConvBN3D(c, c, norm=norm)
        self.pre1_0 = ConvBN3D(c, c, norm=norm)
        self.pre1_1 = ConvBN3D(c, c, relu=False, norm=norm)
        self.hourglass = Hourglass(c, norm)
        self.head0 = ConvBN3D(c, c, norm=norm)
        self.head1 = tnn.Conv3d(c, 1, 3, 1, 1, bias=False)

    def forward(self, vol, head: bool = True):
        x = self.pre0_1(self.pre0_0(vol))
        x = x + self.pre1_1(self.pre1_0(x))
        feat = self.hourglass(x)
        cost = self.head1(self.head0(feat))[:, 0] if head else None
        return feat, cost


def gwc_volume(fl, fr, dmax: int, groups: int):
    """[B, C, H, W] pair -> [B, G, D, H, W], zero where w < d (GwcNet's build_gwc_volume)."""
    B, C, H, W = fl.shape
    vol = fl.new_zeros((B, groups, dmax, H, W))
    for d in range(dmax):
        if d > 0:
            vol[:, :, d, :, d:] = (fl[..., d:] * fr[..., :-d]).view(B, groups, C // groups, H,
                                                                      W - d).mean(2)
        else:
            vol[:, :, 0] = (fl * fr).view(B, groups, C // groups, H, W).mean(2)
    return vol


def concat_volume(cl, cr, dmax: int):
    B, C, H, W = cl.shape
    vol = cl.new_zeros((B, 2 * C, dmax, H, W))
    for d in range(dmax):
        if d > 0:
            vol[:, :C, d, :, d:] = cl[..., d:]
            vol[:, C:, d, :, d:] = cr[..., :-d]
        else:
            vol[:, :C, 0] = cl
            vol[:, C:, 0] = cr
    return vol


class StereoPart(tnn.Module):
    """left, right [B, 3, H, W] -> initial disparities [K, B, H, W] (px), k = 0 coarsest."""

    def __init__(self, cfg, channels_last: bool = True):
        super().__init__()
        self.cfg = cfg
        self.channels_last = channels_last
        self.features = FeatureExtractor(cfg)
        cin = cfg.num_groups + 2 * cfg.concat_channels
        for k in range(cfg.scales):
            self.add_module(f"gamma{k}", Gamma(cin + (cfg.gamma_channels if k else 0),
                                               cfg.gamma_channels, cfg.norm))

    def forward(self, left, right, heads: Sequence[int] | None = None):
        c = self.cfg
        K = c.scales
        heads = range(K) if heads is None else heads
        B, _, H, W = left.shape
        x = torch.cat([left, right], 0)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        g, cf = self.features(x)
        gl, gr, cl, cr = g[:B], g[B:], cf[:B], cf[B:]
        prev, out = None, []
        for k in range(K):
            f = 2 ** (K - 1 - k)
            pool = (lambda t: F.avg_pool2d(t, f)) if f > 1 else (lambda t: t)
            dk = c.max_disp // (4 * f)
            vol = torch.cat([gwc_volume(pool(gl), pool(gr), dk, c.num_groups),
                             concat_volume(pool(cl), pool(cr), dk)], 1)
            if prev is not None:
                vol = torch.cat([F.interpolate(prev, scale_factor=2, mode="trilinear",
                                               align_corners=False), vol], 1)
            if self.channels_last:
                vol = vol.contiguous(memory_format=torch.channels_last_3d)
            prev, cost = getattr(self, f"gamma{k}")(vol, head=k in heads)
            if cost is None:
                continue
            prob = torch.softmax(cost, dim=1)
            planes = torch.arange(cost.shape[1], dtype=cost.dtype).view(1, -1, 1, 1)
            disp = (prob * planes).sum(1, keepdim=True)
            up = F.interpolate(disp, size=(H, W), mode="bilinear", align_corners=False)
            out.append(up[:, 0] * (W / disp.shape[-1]))
        return torch.stack(out)


def stereo_loss(disp_init, gt, max_disp: float, weights=(0.5, 0.7, 1.0)):
    """losses.stereodiffuer_loss without refined terms: sum_k eta_k masked MSE."""
    valid = ((gt > 0) & (gt < max_disp)).to(gt.dtype)
    w = weights[len(weights) - disp_init.shape[0]:]
    total = 0.0
    for k in range(disp_init.shape[0]):
        total = total + w[k] * (valid * (disp_init[k] - gt) ** 2).sum() / valid.sum().clamp(min=1)
    return total


def load_flax_variables(model: StereoPart, variables: Mapping[str, Mapping]) -> int:
    """Copies a flattened Flax tree {"params": {"a/b/kernel": array}, "batch_stats": {...}}
    onto the modules of the same names; returns the number of tensors copied. Every torch
    tensor must be matched, and every Flax array of the stereo part used."""
    state = model.state_dict()
    done = set()

    def put(key, value):
        if key not in state:
            raise KeyError(f"no torch tensor {key} for the Flax variable")
        t = torch.from_numpy(np.ascontiguousarray(value)).to(state[key].dtype)
        if t.shape != state[key].shape:
            raise ValueError(f"{key}: Flax shape {tuple(t.shape)} vs torch {tuple(state[key].shape)}")
        state[key].copy_(t)
        done.add(key)

    transposed = {n for n, m in model.named_modules() if isinstance(m, tnn.ConvTranspose3d)}
    for collection, tree in variables.items():
        for path, value in tree.items():
            parts = path.split("/")
            if parts[0] not in ("features",) and not parts[0].startswith("gamma"):
                continue  # SAP, attention, U-Net: not part of the stereo part
            value = np.asarray(value, np.float32)
            name = ".".join(p for p in parts[:-1] if p not in ("bn", "gn"))
            leaf = parts[-1]
            if parts[-2] in ("bn", "gn"):
                name = name + ".op"
            mod = name.replace("features.layer", "features.layer")
            if leaf == "kernel":
                if value.ndim == 4:  # [kh, kw, Cin, Cout] -> [Cout, Cin, kh, kw]
                    value = value.transpose(3, 2, 0, 1)
                elif mod in transposed:  # [kd, kh, kw, Cin, Cout] -> [Cin, Cout, kd, kh, kw]
                    value = value.transpose(3, 4, 0, 1, 2)
                else:  # -> [Cout, Cin, kd, kh, kw]
                    value = value.transpose(4, 3, 0, 1, 2)
                put(mod + ".weight", value)
            elif leaf == "scale":
                put(mod + ".weight", value)
            elif leaf == "bias":
                put(mod + ".bias", value)
            elif leaf == "mean":
                put(mod + ".running_mean", value)
            elif leaf == "var":
                put(mod + ".running_var", value)
            else:
                raise KeyError(f"unexpected Flax variable {collection}/{path}")
    missing = [k for k in state if k not in done and not k.endswith("num_batches_tracked")]
    if missing:
        raise KeyError(f"torch tensors without a Flax variable: {missing[:5]} ...")
    return len(done)
