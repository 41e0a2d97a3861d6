#!/usr/bin/env python3
"""The peer of `gaze bench`: the paper's procedures written plainly in PyTorch, same shapes.

What it times (each the best of several runs, at 1 and 2 threads, fp32):
- plan: view control after a p change, reading (a) of docs/method.md: the loss at all
  N_init = 30000 random u through the whole network, the best kept, then N_epoch = 2
  steps, each a gradient (autograd) and the loss at 100 log-spaced rates;
- pb: the online PB update cycle: N_epoch = 3 steps of momentum SGD on p over a
  200-sample buffer, the NLL by autograd (the weights need no gradient);
- epoch: one training epoch over 6000 samples at batch 200 (Adam on W and the PB table;
  0.9 trained, 0.1 evaluated), the NLL;
- clip: a ViT-B/32 image tower (224², 12 layers of width 768) and the text tower
  (77 tokens, 12 layers of width 512) built from torch.nn.TransformerEncoderLayer, random
  weights, one image / one text.

Shapes: N_u = 4 joints + N_p = 2, hidden {100, 300, 500}, output 2 × (512 + 4).
Prints one JSON object. The weights are random: speed does not depend on their values.

Run (the wheel `scripts/install-libtorch.sh` cached carries the same libtorch as gaze):
    python3 scripts/bench-peer.py [--only plan,pb,epoch,clip] [--threads 1,2]
`gaze bench --peer` sets up the environment (scripts/peer-venv.sh) and runs this.
"""
import argparse
import json
import math
import os
import sys
import time

# The CPU-only wheel set-up (scripts/peer-venv.sh) stubs the CUDA libraries that the wheel's
# Python module links; lazy binding keeps them from being resolved.
sys.setdlopenflags(os.RTLD_LAZY | os.RTLD_GLOBAL)
import torch  # noqa: E402

N_U, N_P, N_S = 4, 2, 512 + 4
HIDDEN = (100, 300, 500)


def net():
    sizes = (N_U + N_P,) + HIDDEN
    layers = []
    for a, b in zip(sizes, sizes[1:]):
        layers += [torch.nn.Linear(a, b), torch.nn.Tanh()]
    layers.append(torch.nn.Linear(HIDDEN[-1], 2 * N_S))
    return torch.nn.Sequential(*layers)


def nll(out, s):
    mean, lv = out[:, :N_S], out[:, N_S:].clamp(-10.0, 10.0)
    return 0.5 * (lv + (mean - s) ** 2 * torch.exp(-lv) + math.log(2 * math.pi)).mean()


def best_of(f, n):
    f()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return min(ts)


def bench_plan(m, n):
    for prm in m.parameters():
        prm.requires_grad_(False)
    u0 = torch.rand(30000, N_U) * 2 - 1
    q = torch.nn.functional.normalize(torch.randn(512), dim=0)
    lo, hi = -torch.ones(N_U), torch.ones(N_U)
    gam = torch.logspace(-4, -1, 100)
    state = {"p": 0}

    def loss_of(u, p):
        x = torch.cat([u, p.expand(u.shape[0], N_P)], 1)
        out = m(x)
        v, tau = out[:, :512], out[:, 512:N_S]
        return 1e-4 * tau.norm(dim=1) - v @ q

    def plan():
        # A new p each time: nothing from the last plan can be reused.
        state["p"] += 1
        p = torch.full((N_P,), 0.01 * state["p"])
        with torch.no_grad():
            l0 = loss_of(u0, p)
        i = int(l0.argmin())
        u, lu = u0[i : i + 1].clone(), l0[i : i + 1]
        for _ in range(2):
            x = u.detach().requires_grad_(True)
            g = torch.autograd.grad(loss_of(x, p).sum(), x)[0]
            with torch.no_grad():
                cand = (u - gam.view(-1, 1) * g).clamp(lo, hi)
                lc = loss_of(cand, p)
                j = int(lc.argmin())
                if lc[j] < lu[0]:
                    u, lu = cand[j : j + 1], lc[j : j + 1]
        return u

    return best_of(plan, n)


def bench_pb(m, n):
    for prm in m.parameters():
        prm.requires_grad_(False)
    u = torch.rand(200, N_U) * 2 - 1
    s = torch.randn(200, N_S)
    st = {"p": torch.zeros(N_P), "vel": torch.zeros(N_P)}

    def cycle():
        for _ in range(3):
            p = st["p"].detach().requires_grad_(True)
            x = torch.cat([u, p.view(1, -1).expand(200, -1)], 1)
            g = torch.autograd.grad(nll(m(x), s), p)[0]
            with torch.no_grad():
                st["vel"] = st["vel"] * 0.9 + g
                st["p"] = st["p"] - st["vel"] * 1e-2

    return best_of(cycle, n)


def bench_epoch(m, n):
    for prm in m.parameters():
        prm.requires_grad_(True)
    u = torch.rand(6000, N_U) * 2 - 1
    s = torch.randn(6000, N_S)
    trial = torch.randint(0, 6, (6000,))
    pb = torch.zeros(6, N_P, requires_grad=True)
    opt = torch.optim.Adam([{"params": m.parameters(), "lr": 1e-3}, {"params": [pb], "lr": 1e-2}])
    n_train = 5400

    def epoch():
        perm = torch.randperm(n_train)
        for b0 in range(0, n_train, 200):
            ix = perm[b0 : b0 + 200]
            x = torch.cat([u[ix], pb[trial[ix]]], 1)
            loss = nll(m(x), s[ix])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        with torch.no_grad():
            x = torch.cat([u[n_train:], pb[trial[n_train:]]], 1)
            nll(m(x), s[n_train:]).item()

    return best_of(epoch, n)


def tower(width, layers, heads):
    layer = torch.nn.TransformerEncoderLayer(
        width, heads, 4 * width, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
    )
    return torch.nn.TransformerEncoder(layer, layers, enable_nested_tensor=False).eval()


def bench_clip(n):
    patch = torch.nn.Conv2d(3, 768, 32, 32, bias=False)
    img_tower, txt_tower = tower(768, 12, 12), tower(512, 12, 8)
    img = torch.randn(1, 3, 224, 224)
    txt = torch.randn(1, 77, 512)
    # The text tower is causal, as CLIP's.
    mask = torch.full((77, 77), float("-inf")).triu(1)

    def image():
        with torch.inference_mode():
            x = patch(img).flatten(2).transpose(1, 2)
            x = torch.cat([torch.zeros(1, 1, 768), x], 1)
            return img_tower(x)

    def text():
        with torch.inference_mode():
            return txt_tower(txt, mask=mask)

    return best_of(image, n), best_of(text, n)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default="plan,pb,epoch,clip")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--runs", type=int, default=5)
    a = ap.parse_args()
    only = set(a.only.split(","))
    torch.manual_seed(0)
    out = {"torch": torch.__version__, "results": []}
    for th in [int(t) for t in a.threads.split(",")]:
        torch.set_num_threads(th)
        r = {"threads": th}
        if "plan" in only:
            r["plan_new_p_ms"] = 1e3 * bench_plan(net(), a.runs)
        if "pb" in only:
            r["pb_update_ms"] = 1e3 * bench_pb(net(), a.runs * 4)
        if "epoch" in only:
            r["epoch_s"] = bench_epoch(net(), max(2, a.runs // 2))
        if "clip" in only:
            i, t = bench_clip(a.runs)
            r["clip_image_ms"], r["clip_text_ms"] = 1e3 * i, 1e3 * t
        out["results"].append(r)
        print(json.dumps(r), file=sys.stderr)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
