"""The CPU anchors on this machine: a training update of the same RSSM and TSSM, and RSSM CEM planning, in PyTorch.

Issue 4's CPU targets are "2x faster than the anchors' PyTorch training step on the same machine", but the anchors
were timed on another box. This script is our own PyTorch implementation of the same architectures (layer for
layer, the parameter counts of ``worldmodel info``) and losses, in the style of the anchors' code: NCHW convolutions
over all B x T frames at once, a Python loop over time with ``nn.GRUCell`` for the RSSM (PlaNet), a pre-LN
transformer over the whole sequence for the TSSM (TransDreamer), Adam / AdamW with gradient clipping. It is not the
anchors' code, so it measures what PyTorch does with this work on this CPU, not their exact programs.

    pip install torch   # not a clothwm dependency
    python benchmarks/torch_reference.py --models rssm tssm --steps 3
    python benchmarks/torch_reference.py --plan --repeats 3

Prints one JSON line per model (``s_per_update`` = median after one warm-up update; ``ms_per_action`` likewise).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time

import torch
from torch import nn
import torch.nn.functional as F

A = 4  # action dimension


def encoder(chans, act):
    layers = []
    for a, b in zip((3,) + chans[:-1], chans):
        layers += [nn.Conv2d(a, b, 4, stride=2), act()]
    return nn.Sequential(*layers, nn.Flatten())


class Decoder(nn.Module):
    def __init__(self, feat, embed, chans, act):
        super().__init__()
        self.dense = nn.Linear(feat, embed)
        layers = []
        for i, (a, b, k) in enumerate(zip((embed,) + chans, chans + (3,), (5, 5, 6, 6))):
            layers.append(nn.ConvTranspose2d(a, b, k, stride=2))
            if i < len(chans):
                layers.append(act())
        self.deconvs = nn.Sequential(*layers)

    def forward(self, x):
        return self.deconvs(self.dense(x)[:, :, None, None])


def mlp(dims, act):
    layers = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers.append(act())
    return nn.Sequential(*layers)


def gauss(raw, min_std):
    mean, s = raw.chunk(2, -1)
    std = F.softplus(s) + min_std if min_std is not None else 2 * torch.sigmoid(s / 2)
    return mean, std


def kl(m1, s1, m2, s2):
    return (torch.log(s2 / s1) + (s1**2 + (m1 - m2) ** 2) / (2 * s2**2) - 0.5).sum(-1)


def balanced_kl(pm, ps, qm, qs, scale, balance, free):
    lhs = kl(pm, ps, qm.detach(), qs.detach()).mean()
    rhs = kl(pm.detach(), ps.detach(), qm, qs).mean()
    return scale * ((1 - balance) * lhs.clamp(min=free) + balance * rhs.clamp(min=free))


class RSSM(nn.Module):
    deter, stoch, hidden = 200, 30, 200

    def __init__(self):
        super().__init__()
        self.encoder = encoder((32, 64, 128, 256), nn.ReLU)
        self.embed_sa = nn.Linear(self.stoch + A, self.hidden)
        self.gru = nn.GRUCell(self.hidden, self.deter)
        self.prior = mlp([self.deter, self.hidden, 2 * self.stoch], nn.ReLU)
        self.post = mlp([self.deter + 1024, self.hidden, 2 * self.stoch], nn.ReLU)
        feat = self.deter + self.stoch
        self.decoder = Decoder(feat, 1024, (128, 64, 32), nn.ReLU)
        self.reward = mlp([feat, 200, 200, 1], nn.ReLU)

    def advance(self, h, z, a):
        return self.gru(F.relu(self.embed_sa(torch.cat([z, a], -1))), h)

    def loss(self, images, actions, rewards):
        B, T = actions.shape[:2]
        embed = self.encoder(images.flatten(0, 1)).view(B, T, -1)
        h, z = images.new_zeros(B, self.deter), images.new_zeros(B, self.stoch)
        hs, zs, post, prior = [], [], [], []
        for t in range(T):
            h = self.advance(h, z, actions[:, t])
            pm, ps = gauss(self.prior(h), 0.1)
            qm, qs = gauss(self.post(torch.cat([h, embed[:, t]], -1)), 0.1)
            z = qm + qs * torch.randn_like(qs)
            hs.append(h), zs.append(z), post.append((qm, qs)), prior.append((pm, ps))
        hs, zs = torch.stack(hs, 1), torch.stack(zs, 1)
        qm, qs = (torch.stack(x, 1) for x in zip(*post))
        pm, ps = (torch.stack(x, 1) for x in zip(*prior))
        feat = torch.cat([hs, zs], -1)
        recon = self.decoder(feat.flatten(0, 1))
        img = ((recon - images.flatten(0, 1)) ** 2).sum((1, 2, 3)).mean()
        rew = ((self.reward(feat)[..., 0] - rewards) ** 2).mean()
        loss = img + rew + balanced_kl(qm, qs, pm, ps, 1.0, 0.8, 1.0)
        # Latent overshooting, distance 2 (PlaNet-ClothPick): two open-loop steps from every posterior state.
        h, z = hs[:, :-2].flatten(0, 1), zs[:, :-2].flatten(0, 1)
        for d in (1, 2):
            h = self.advance(h, z, actions[:, d:T - 2 + d].flatten(0, 1))
            om, os_ = gauss(self.prior(h), 0.1)
            z = om + os_ * torch.randn_like(os_)
        tm, ts = qm[:, 2:].flatten(0, 1).detach(), qs[:, 2:].flatten(0, 1).detach()
        return loss + 0.1 * kl(tm, ts, om, os_).mean().clamp(min=1.0)


class Block(nn.Module):
    def __init__(self, d=600, heads=8, head_dim=64, ffn=1024, drop=0.1):
        super().__init__()
        w = heads * head_dim
        self.heads, self.head_dim = heads, head_dim
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * w, bias=False)
        self.out = nn.Linear(w, d, bias=False)
        self.ffn = nn.Sequential(nn.Linear(d, ffn), nn.ReLU(), nn.Linear(ffn, d))
        self.drop = nn.Dropout(drop)

    def forward(self, x, mask):
        B, T, _ = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(B, T, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        s = (q @ k.transpose(-1, -2)) / math.sqrt(self.head_dim)
        y = (s.masked_fill(~mask, -1e30).softmax(-1) @ v).transpose(1, 2).reshape(B, T, -1)
        x = x + self.drop(self.out(y))
        return x + self.drop(self.ffn(self.ln2(x)))


class TSSM(nn.Module):
    d, stoch = 600, 32

    def __init__(self):
        super().__init__()
        self.encoder = encoder((48, 96, 192, 384), nn.ELU)
        self.post = mlp([1536, 600, 2 * self.stoch], nn.ELU)
        self.token = nn.Linear(self.stoch + A, self.d)
        self.blocks = nn.ModuleList([Block() for _ in range(4)])
        self.prior = mlp([self.d, 600, 2 * self.stoch], nn.ELU)
        feat = self.d + self.stoch
        self.decoder = Decoder(feat, 1536, (192, 96, 48), nn.ELU)
        self.reward = mlp([feat, 400, 400, 400, 400, 1], nn.ELU)
        self.drop = nn.Dropout(0.1)

    def loss(self, images, actions, rewards):
        B, T = actions.shape[:2]
        embed = self.encoder(images.flatten(0, 1)).view(B, T, -1)
        qm, qs = gauss(self.post(embed), None)
        z = qm + qs * torch.randn_like(qs)
        z_prev = torch.cat([z.new_zeros(B, 1, self.stoch), z[:, :-1]], 1)
        pos = torch.arange(T, dtype=torch.float32)
        inv = 1.0 / (10000.0 ** (torch.arange(0, self.d, 2, dtype=torch.float32) / self.d))
        ang = pos[:, None] * inv
        x = F.elu(self.token(torch.cat([z_prev, actions], -1))) + torch.cat([ang.sin(), ang.cos()], -1)
        x = self.drop(x)
        mask = torch.ones(T, T, dtype=torch.bool).tril()
        for blk in self.blocks:
            x = blk(x, mask)
        pm, ps = gauss(self.prior(x), None)
        feat = torch.cat([x, z], -1)
        recon = self.decoder(feat.flatten(0, 1))
        n = recon[0].numel()
        err = ((recon - images.flatten(0, 1)) ** 2).sum((1, 2, 3))
        img = (0.5 * err / 0.25 + n * (math.log(0.5) + 0.5 * math.log(2 * math.pi))).mean()
        rew = (0.5 * (self.reward(feat)[..., 0] - rewards) ** 2).mean()
        return img + rew + balanced_kl(qm, qs, pm, ps, 0.1, 0.8, 0.0)


def cpu_model() -> str:
    names = [ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")]
    return names[0] if names else platform.machine()


def bench(name, steps, batch, seq):
    torch.manual_seed(0)
    model = RSSM() if name == "rssm" else TSSM()
    params = sum(p.numel() for p in model.parameters())
    # Layer-for-layer check against `worldmodel info --config configs/worldmodel/<name>.yaml` (rgb in and out).
    expected = {"rssm": 5_129_820, "tssm": 22_491_836}[name]
    if params != expected:
        raise SystemExit(f"{name}: {params:,} parameters, clothwm's model has {expected:,}: the architectures differ")
    if name == "rssm":
        opt = torch.optim.Adam(model.parameters(), lr=1e-3, eps=1e-4)
    else:
        opt = torch.optim.AdamW(model.parameters(), lr=2e-4, eps=1e-5, weight_decay=1e-6)
    images = torch.rand(batch, seq, 3, 64, 64)
    actions = torch.rand(batch, seq, A) * 2 - 1
    rewards = torch.rand(batch, seq)
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss = model.loss(images, actions, rewards)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 1000.0)
        opt.step()
        times.append(time.perf_counter() - t0)
    return {
        "bench": "torch_train", "model": name, "params": params, "batch": batch, "seq_len": seq,
        "s_per_update": statistics.median(times[1:] or times), "times": times, "loss": loss.item(),
        "torch": torch.__version__, "threads": torch.get_num_threads(), "cpu": cpu_model(),
    }


@torch.no_grad()
def plan(repeats, population=5000, iterations=100, elites=500):
    """ms per action of ClothMaskPick's CEM (horizon 1) through the RSSM: sample, clip, score the imagined
    reward, keep the cheapest on-mask elites, refit; as ``benchmarks/planners.py --models rssm`` times ours."""
    torch.manual_seed(0)
    model = RSSM().eval()
    h, z = torch.randn(1, model.deter), torch.randn(1, model.stoch)
    mask = torch.zeros(64, 64, dtype=torch.bool)
    mask[16:48, 12:52] = True
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        mean, std = torch.zeros(4), torch.ones(4)
        for _ in range(iterations):
            a = (mean + std * torch.randn(population, 4)).clamp(-1, 1)
            px = ((a[:, :2] + 1) * 32).long().clamp(0, 63)
            valid = mask[px[:, 1], px[:, 0]]
            hn = model.advance(h.expand(population, -1), z.expand(population, -1), a)
            zn = gauss(model.prior(hn), 0.1)[0]
            cost = -model.reward(torch.cat([hn, zn], -1))[:, 0]
            best = cost.masked_fill(~valid, math.inf).topk(elites, largest=False).indices
            mean, std = a[best].mean(0), a[best].std(0)
        times.append(time.perf_counter() - t0)
    return {"bench": "torch_plan", "model": "rssm", "population": population, "iterations": iterations,
            "ms_per_action": 1e3 * statistics.median(times[1:]), "times": times, "torch": torch.__version__,
            "threads": torch.get_num_threads(), "cpu": cpu_model()}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", default=["rssm", "tssm"], choices=["rssm", "tssm"])
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--seq", type=int, default=50)
    p.add_argument("--plan", action="store_true", help="time RSSM CEM planning instead of training")
    p.add_argument("--repeats", type=int, default=3, help="planning: actions timed after one warm-up")
    args = p.parse_args()
    if args.plan:
        print(json.dumps(plan(args.repeats)), flush=True)
        return
    for name in args.models:
        print(json.dumps(bench(name, args.steps, args.batch, args.seq)), flush=True)


if __name__ == "__main__":
    main()
