#!/usr/bin/env python3
"""The DPT of crates/nn in PyTorch, timed on the same work as `bsp bench dpt` (for `bsp bench dpt --vs-torch`).

Same architecture (state/action linear embeddings interleaved, learned mask token, sinusoidal positions counted
from the newest token, pre-norm encoder with ReLU MLPs, final LayerNorm, SimNorm in groups of 8, linear state and
action decoders), same shapes (obs 24, act 6, full windows), same work per measurement: inference = the
next-state query's error for a batch (no grad); training update = masked-reconstruction loss + next-state error,
backward, AdamW (eps 1e-8). Prints one JSON object with a row per measurement (median of --reps after a warm-up).
Run with the venv of scripts/sb3/setup_venv.sh.
"""
import argparse
import json
import math
import time

import torch
from torch import nn


class Dpt(nn.Module):
    def __init__(self, obs=24, act=6, d=64, layers=2, heads=4, mlp=4, group=8):
        super().__init__()
        self.d, self.group = d, group
        self.state_embed = nn.Linear(obs, d)
        self.action_embed = nn.Linear(act, d)
        self.mask_token = nn.Parameter(torch.randn(d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, heads, d * mlp, dropout=0.0, activation="relu", batch_first=True,
                                           norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.dec_state = nn.Linear(d, obs)
        self.dec_action = nn.Linear(d, act)

    def pe(self, t):
        p = torch.arange(t - 1, -1, -1, dtype=torch.float64).unsqueeze(1)
        j = torch.arange(0, self.d // 2, dtype=torch.float64)
        angle = p / torch.pow(10000.0, 2 * j / self.d)
        out = torch.zeros(t, self.d, dtype=torch.float64)
        out[:, 0::2], out[:, 1::2] = torch.sin(angle), torch.cos(angle)
        return out.float()

    def backbone(self, states, actions, mask=None, query=False):
        b, l, _ = states.shape
        x = torch.stack([self.state_embed(states), self.action_embed(actions)], 2).reshape(b, 2 * l, self.d)
        if mask is not None:
            x = torch.where(mask.unsqueeze(2), self.mask_token.expand_as(x), x)
        if query:
            x = torch.cat([x, self.mask_token.expand(b, 1, self.d)], 1)
        x = x + self.pe(x.shape[1])
        h = self.norm(self.encoder(x))
        bt = h.shape[:2]
        return torch.softmax(h.reshape(*bt, self.d // self.group, self.group), -1).reshape(*bt, self.d)

    def next_state_error(self, states, actions, nxt):
        h = self.backbone(states, actions, query=True)
        return ((self.dec_state(h[:, -1]) - nxt) ** 2).sum(1)

    def masked_loss(self, states, actions, mask):
        h = self.backbone(states, actions, mask=mask)
        b, t, d = h.shape
        pairs = h.reshape(b, t // 2, 2, d)
        ps, pa = self.dec_state(pairs[:, :, 0]), self.dec_action(pairs[:, :, 1])
        m = mask.reshape(b, t // 2, 2).float()
        es = (((ps - states) ** 2).mean(2) * m[:, :, 0]).sum() / m[:, :, 0].sum().clamp_min(1)
        ea = (((pa - actions) ** 2).mean(2) * m[:, :, 1]).sum() / m[:, :, 1].sum().clamp_min(1)
        return es + ea


def median_time(reps, f):
    f()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return sorted(ts)[len(ts) // 2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--infer-batch", default="8,16")
    ap.add_argument("--train-batch", default="256,1024")
    ap.add_argument("--window", type=int, default=32)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    l = a.window
    model = Dpt()
    rows = []

    def data(b):
        s, ac, nx = torch.rand(b, l, 24) * 2 - 1, torch.rand(b, l, 6) * 2 - 1, torch.rand(b, 24) * 2 - 1
        mask = torch.rand(b, 2 * l) < 0.3
        return s, ac, nx, mask

    for b in [int(x) for x in a.infer_batch.split(",")]:
        s, ac, nx, _ = data(b)

        def infer():
            with torch.no_grad():
                model.next_state_error(s, ac, nx).sum().item()

        secs = median_time(a.reps, infer)
        rows.append({"kind": "inference", "batch": b, "window": l, "seconds_median": secs,
                     "windows_per_sec": b / secs})
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, eps=1e-8)
    for b in [int(x) for x in a.train_batch.split(",")]:
        s, ac, nx, mask = data(b)

        def update():
            loss = model.masked_loss(s, ac, mask) + model.next_state_error(s, ac, nx).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        secs = median_time(a.reps, update)
        rows.append({"kind": "train update", "batch": b, "window": l, "seconds_median": secs,
                     "windows_per_sec": b / secs})
    print(json.dumps({"torch": torch.__version__, "threads": torch.get_num_threads(), "rows": rows}))


if __name__ == "__main__":
    main()
