"""build-set's k-means against scikit-learn's MiniBatchKMeans (the paper's method), same psi.

    python benchmarks/build_set.py --dataset D --sf S [--k 10000] [--threads 2]
    python benchmarks/build_set.py --dataset D --synthetic      # an untrained SFNet (seed 0)

1. psi(x, a) of every sample of the dataset, with the sf's network (or, with --synthetic, a
   freshly initialised SFNet: a real network on the real views, just untrained).
2. ours: the stage's own code: distinct (x, a) pairs with counts, psi of each, weighted
   Lloyd k-means, the counts of every sample (with --fit-samples below the dataset size,
   also the streaming assignment pass over all samples).
3. scikit-learn: MiniBatchKMeans(n_clusters=k, random_state=seed) with its defaults
   (k-means++ start, batch 1024, early stop) fitted on the psi of all samples; fit
   computes the labels of all samples, so its time includes the final assignment.
Both sets of centres are scored with the same function: the sum over all samples of the
squared distance to the nearest centre (scikit-learn's ``inertia``).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from esc_cli.base.artifacts import open_artifact
from esc_cli.base.data import open_dataset
from esc_cli.pretrain.embodied_set import (
    FIT_CAP,
    distinct,
    distinct_psi,
    fit_ranges,
    kmeans,
    stream,
)
from esc_cli.pretrain.projection import Projection


def psi_network(args):
    if args.synthetic:
        from esc_cli.pretrain.networks import SFNet

        torch.manual_seed(0)
        return SFNet(latent_dim=args.latent_dim).eval()
    from esc_cli.pretrain.sf import load_sf

    return load_sf(args.sf)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--sf", help="an sf artifact trained on the dataset")
    parser.add_argument("--synthetic", action="store_true", help="untrained SFNet instead")
    parser.add_argument("--latent-dim", type=int, default=32, help="with --synthetic")
    parser.add_argument("--k", type=int, default=10_000)
    parser.add_argument("--fit-samples", type=int, default=0, help="0: all, up to the cap")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--skip-sklearn", action="store_true")
    parser.add_argument("--timing-only", action="store_true",
                        help="time ours only: no scikit-learn, no scoring on every psi")
    args = parser.parse_args()
    if not args.synthetic and not args.sf:
        parser.error("pass --sf or --synthetic")
    torch.set_num_threads(args.threads)
    ds = open_artifact(args.dataset, kind="dataset")
    group = open_dataset(ds)
    n_domains, per_domain = int(ds.config["domains"]), int(ds.config["samples_per_domain"])
    n = n_domains * per_domain
    fit_samples = args.fit_samples or min(n, FIT_CAP)
    net = psi_network(args)

    @torch.no_grad()
    def psi_fn(obs: np.ndarray, action: np.ndarray) -> torch.Tensor:
        return torch.cat([net.psi(torch.from_numpy(o), torch.from_numpy(a).long())
                          for o, a in zip(np.array_split(obs, max(1, len(obs) // 8192)),
                                          np.array_split(action, max(1, len(action) // 8192)),
                                          strict=True)])

    results: dict = {"samples": n, "k": args.k, "threads": args.threads,
                     "fit_samples": fit_samples, "psi": "synthetic" if args.synthetic else "sf"}
    with threadpool_limits(args.threads):
        # -- ours ---------------------------------------------------------------------------
        t0 = time.perf_counter()
        points, weights = distinct_psi(stream(group, fit_ranges(n_domains, per_domain,
                                                                fit_samples)), psi_fn)
        t_psi = time.perf_counter() - t0
        result = kmeans(points, weights, args.k, seed=args.seed)
        t_fit = time.perf_counter() - t0 - t_psi
        if fit_samples == n:
            counts = torch.zeros(args.k, dtype=torch.int64).index_add_(0, result.labels, weights)
        else:  # the streaming assignment pass of the stage
            projection, counts = Projection(result.centres), torch.zeros(args.k, dtype=torch.int64)
            for batch in stream(group, [(0, n)]):
                _, obs, action, c = distinct(batch)
                index, _ = projection.nearest_index(psi_fn(obs, action))
                counts.index_add_(0, index, torch.from_numpy(c))
        t_ours = time.perf_counter() - t0
        assert int(counts.sum()) == n
        print(f"ours: {fit_samples} fit samples -> {len(points)} distinct (x, a) pairs; "
              f"dedup + psi {t_psi:.1f} s, k-means ({result.init} start, {result.iterations} "
              f"updates) {t_fit:.1f} s, assignment {t_ours - t_psi - t_fit:.1f} s; "
              f"total {t_ours:.1f} s", flush=True)

        results["ours"] = {"distinct_pairs": len(points), "init": result.init,
                           "iterations": result.iterations, "seconds_dedup_psi": round(t_psi, 2),
                           "seconds_kmeans": round(t_fit, 2),
                           "seconds_assign": round(t_ours - t_psi - t_fit, 2),
                           "seconds_total": round(t_ours, 2),
                           "empty_clusters": int((counts == 0).sum())}
        if args.timing_only:
            print(json.dumps(results))
            return
        # -- the psi of every sample, for scikit-learn and for scoring both ------------------
        t1 = time.perf_counter()
        all_psi = torch.cat([psi_fn(b["obs"], b["action"]) for b in stream(group, [(0, n)])])
        t_all_psi = time.perf_counter() - t1
        _, sq = Projection(result.centres).nearest_index(all_psi)
        ours_inertia = float(sq.double().sum())
        results["ours"]["inertia"] = ours_inertia
        print(f"ours: inertia {ours_inertia:.6g} ({ours_inertia / n:.4g} per sample), "
              f"{int((counts == 0).sum())} empty clusters", flush=True)

        if not args.skip_sklearn:
            from sklearn.cluster import MiniBatchKMeans

            t2 = time.perf_counter()
            sk = MiniBatchKMeans(n_clusters=args.k, random_state=args.seed).fit(all_psi.numpy())
            t_sk = time.perf_counter() - t2
            _, sq = Projection(torch.from_numpy(sk.cluster_centers_)).nearest_index(all_psi)
            sk_inertia = float(sq.double().sum())
            sizes = np.bincount(sk.labels_, minlength=args.k)
            results["sklearn"] = {"seconds_fit": round(t_sk, 2),
                                  "seconds_total": round(t_sk + t_all_psi, 2),
                                  "inertia": sk_inertia, "inertia_reported": float(sk.inertia_),
                                  "steps": int(sk.n_steps_),
                                  "empty_clusters": int((sizes == 0).sum())}
            print(f"sklearn MiniBatchKMeans: psi of all {n} samples {t_all_psi:.1f} s, fit "
                  f"{t_sk:.1f} s ({sk.n_steps_} steps); total {t_sk + t_all_psi:.1f} s; "
                  f"inertia {sk_inertia:.6g} ({sk_inertia / n:.4g} per sample), "
                  f"{int((sizes == 0).sum())} empty clusters", flush=True)
            print(f"ours / sklearn: time {t_ours / (t_sk + t_all_psi):.2f}, "
                  f"inertia {ours_inertia / sk_inertia:.3f}")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
