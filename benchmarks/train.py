"""Loader vs training throughput of train-vae / train-sf, side by side.

    python benchmarks/train.py --dataset artifacts/dataset/<id> [--steps 200] [--threads 1]

Measures, in samples per second:
- ``loader``: RandomBatches alone (random chunk-contiguous segments, shuffle buffer,
  background prefetch) yielding train-sf's fields (obs, action, next_obs, domain,
  terminated);
- ``vae step`` / ``sf step``: one optimizer step of each stage on a batch already in memory
  (compute alone);
- ``sf step + loader``: the training loop as train-sf runs it, batches streamed from zarr.
The loader is not the bottleneck when its rate is well above the step rates and the last
line is close to ``sf step``.
"""

from __future__ import annotations

import argparse
import copy
import json
import time

import torch

from esc_cli.base.artifacts import open_artifact
from esc_cli.base.data import RandomBatches, open_dataset, split
from esc_cli.base.device import to_tensor
from esc_cli.pretrain.networks import VAE, DomainClassifier, JSDDiscriminator, SFNet, polyak
from esc_cli.pretrain.sf import FIELDS, Heads, SFConfig, step_losses


def rate(fn, steps: int, batch_size: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    return steps * batch_size / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    B = args.batch_size

    ds = open_artifact(args.dataset, kind="dataset")
    group = open_dataset(ds)
    train, _ = split(ds.config["domains"], ds.config["samples_per_domain"], 0.1)
    n_domains = ds.config["domains"]

    # the loader over several shuffle buffers, so reading and decompression are counted
    loader = RandomBatches(group, train, B, FIELDS, seed=0)
    loader_batches = max(args.steps * 5, 4 * loader.buffer_rows // B)
    loader_iter = iter(loader)
    loader_rate = rate(lambda: next(loader_iter), loader_batches, B)
    loader_iter.close()

    batch = to_tensor(next(iter(RandomBatches(group, train, B, FIELDS, seed=1))), "cpu")
    torch.manual_seed(0)
    vae = VAE(32, 256)
    vae_opt = torch.optim.Adam(vae.parameters(), lr=1e-3)

    def vae_step(obs=batch["obs"]):
        loss, _ = vae.loss(obs)
        vae_opt.zero_grad()
        loss.backward()
        vae_opt.step()

    config = SFConfig()
    sf = SFNet(32, config.hidden)
    heads = Heads(sf, copy.deepcopy(sf).requires_grad_(False), DomainClassifier(32, n_domains),
                  JSDDiscriminator(32))
    sf_opt = torch.optim.Adam([p for m in (heads.sf, heads.classifier, heads.discriminator)
                               for p in m.parameters()], lr=config.lr)
    generator = torch.Generator().manual_seed(0)
    vae.eval()

    def sf_step(b=batch):
        phi = vae.encode_mean(b["obs"])
        loss, _ = step_losses(heads, phi, b, config, generator)
        sf_opt.zero_grad()
        loss.backward()
        sf_opt.step()
        polyak(heads.target, heads.sf, config.tau)

    vae_rate = rate(vae_step, args.steps, B)
    sf_rate = rate(sf_step, args.steps, B)
    streamed = iter(RandomBatches(group, train, B, FIELDS, seed=2))
    streamed_rate = rate(lambda: sf_step(to_tensor(next(streamed), "cpu")), args.steps, B)
    streamed.close()

    rows = {"loader": loader_rate, "vae step": vae_rate, "sf step": sf_rate,
            "sf step + loader": streamed_rate}
    print(f"dataset {ds.path} ({group['obs'].shape[0]:,} samples, chunks of "
          f"{group['obs'].chunks[0]:,}), batch {B}, {args.threads} torch thread(s)")
    print(f"{'':<18}{'samples/s':>12}")
    for name, value in rows.items():
        print(f"{name:<18}{value:>12,.0f}")
    print(f"(loader: {loader_batches:,} batches, {loader.rows_read:,} rows read from zarr)")
    print(json.dumps({k: round(v, 1) for k, v in rows.items()}))


if __name__ == "__main__":
    main()
