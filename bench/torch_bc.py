#!/usr/bin/env python3
"""PyTorch peer of `dexbridge bench train`: times the thesis' BC step on the CPU.

The same network and step as dexbridge::train::bench::candle_bc_throughput:
a 24-512-512-21 ReLU MLP mean with a state-independent log std, the MLE
(negative Gaussian log-likelihood) loss, AdamW (lr 1e-4, weight decay 1e-4),
batch 512, on fixed random data. Prints one JSON line:
{"framework", "version", "threads", "samples_per_s", "ms_per_step"}.

    build/venv-bench/bin/python bench/torch_bc.py --steps 200 --threads 2
"""
import argparse
import json
import math
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Linear(24, 512),
        torch.nn.ReLU(),
        torch.nn.Linear(512, 512),
        torch.nn.ReLU(),
        torch.nn.Linear(512, 21),
    )
    log_std = torch.nn.Parameter(torch.zeros(21))
    opt = torch.optim.AdamW(list(net.parameters()) + [log_std], lr=1e-4, weight_decay=1e-4)
    obs = torch.randn(args.batch, 24)
    act = torch.randn(args.batch, 21).clamp(-1.0, 1.0)
    half_ln_2pi = 0.5 * math.log(2.0 * math.pi)

    def step() -> None:
        mu = net(obs)
        logp = (-0.5 * ((act - mu) * torch.exp(-log_std)) ** 2 - log_std - half_ln_2pi).sum(-1)
        loss = -logp.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(args.warmup):
        step()
    t = time.perf_counter()
    steps = max(1, args.steps)
    for _ in range(steps):
        step()
    s = time.perf_counter() - t
    print(
        json.dumps(
            {
                "framework": "pytorch",
                "version": torch.__version__,
                "threads": torch.get_num_threads(),
                "samples_per_s": steps * args.batch / s,
                "ms_per_step": 1e3 * s / steps,
            }
        )
    )


if __name__ == "__main__":
    main()
