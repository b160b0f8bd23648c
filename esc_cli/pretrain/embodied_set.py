"""`esc build-set`: the embodied set Ω^e, K behaviour prototypes of ψ (Algorithm 1, Sec. 3.2).

1. ψ(x, a) of the dataset's samples (their recorded actions), with the trained SF network,
   in streaming batches. Uniform-random exploration repeats itself, so a batch is first cut
   to its *distinct* (x, a) pairs (the 147 view bytes + the action, compared exactly) and ψ
   is computed once per pair; the pairs of all fit batches are merged with their counts.
2. K-means on the distinct pairs with their counts as sample weights. This has exactly the
   objective of K-means on every sample (a repeated point is the same point, counted
   several times), for a fraction of the work. The algorithm: a k-means++ start when it is
   cheap, else (K = 10,000) K pairs drawn at random by count, then weighted Lloyd iterations
   (assign every pair to its nearest centre, move every centre to the weighted mean of its
   pairs, an empty centre to the pair that costs most) until the objective improves by less
   than ``tol`` (relative) or ``max_iter`` updates. On these data it beats scikit-learn's
   MiniBatchKMeans (the paper's method) in objective and in time: benchmarks/build_set.py.
3. The fit uses ``fit_samples`` samples (all, up to :data:`FIT_CAP`): the first
   ``fit_samples / M`` of every domain, so every domain is in the fit. When that is not the
   whole dataset, a second streaming pass assigns every sample to its nearest prototype.
   ``counts`` and ``inertia`` always cover all samples.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from esc_cli.base.artifacts import Artifact, EscError, damaged, open_artifact
from esc_cli.base.console import progress
from esc_cli.base.data import iter_batches, open_dataset
from esc_cli.base.options import option
from esc_cli.base.writer import ArtifactWriter
from esc_cli.pretrain.projection import Projection

SET_FILE = "prototypes.safetensors"
FIT_CAP = 1_000_000  # default --fit-samples: all samples, at most this many
ROWS = 65_536  # dataset rows read per streaming batch (~10 MB of views)
FIELDS = ("obs", "action")


@dataclass(frozen=True)
class BuildSetConfig:
    """build-set's options (each a flag of ``esc build-set``)."""

    k: int = option(10_000, "N, the number of prototypes.")  # the paper's 10K
    fit_samples: int = option(
        0, f"Samples the clustering is fitted on, spread over all domains (0: all, at most "
           f"{FIT_CAP:,}); every sample is assigned afterwards.")
    seed: int = option(0, "Seed of the k-means start.")
    max_iter: int = option(50, "Lloyd updates at most.")
    tol: float = option(1e-3, "Stop when inertia improves by less than this fraction.")
    # k-means++ while cheap (k x pairs <= KPP_MAX_WORK)
    init: str = option("auto", "Start: auto (k-means++ while cheap, else random pairs by "
                               "count), k-means++ or random.")

    def validate(self) -> None:
        if self.k < 1:
            raise EscError(f"--k {self.k}: must be at least 1")
        if self.fit_samples < 0:
            raise EscError(f"--fit-samples {self.fit_samples}: must be 0 (all) or more")
        if self.seed < 0:
            raise EscError(f"--seed {self.seed}: must be 0 or more")
        if self.max_iter < 1:
            raise EscError(f"--max-iter {self.max_iter}: must be at least 1")
        if not self.tol >= 0:
            raise EscError(f"--tol {self.tol}: must be 0 or more")
        if self.init not in ("auto", "k-means++", "random"):
            raise EscError(f"--init {self.init}: must be auto, k-means++ or random")


# -- distinct (x, a) pairs ---------------------------------------------------------------------
def pair_keys(obs: np.ndarray, action: np.ndarray) -> np.ndarray:
    """(B,7,7,3) uint8, (B,) -> (B,) opaque keys: the 147 view bytes and the action byte."""
    rows = np.concatenate([obs.reshape(len(obs), -1), action.reshape(-1, 1).astype(np.uint8)],
                          axis=1)  # (B, 148)
    rows = np.ascontiguousarray(rows)
    return rows.view(np.dtype((np.void, rows.shape[1]))).ravel()


def distinct(batch: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A batch's distinct pairs: keys (U,), obs (U,7,7,3), action (U,), counts (U,) int64."""
    keys, first, counts = np.unique(pair_keys(batch["obs"], batch["action"]),
                                    return_index=True, return_counts=True)
    return keys, batch["obs"][first], batch["action"][first], counts.astype(np.int64)


PsiFn = Callable[[np.ndarray, np.ndarray], torch.Tensor]  # (U,7,7,3), (U,) -> (U, d)


def distinct_psi(batches: Iterator[dict], psi_fn: PsiFn, on_rows=None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """ψ and count of every distinct pair in ``batches``: (U, d) float32, (U,) int64 (cpu)."""
    keys, psis, counts = [], [], []
    for batch in batches:
        k, obs, action, c = distinct(batch)
        keys.append(k)
        psis.append(psi_fn(obs, action).float().cpu())
        counts.append(c)
        if on_rows:
            on_rows(len(batch["action"]))
    all_keys = np.concatenate(keys)
    _, first, inverse = np.unique(all_keys, return_index=True, return_inverse=True)
    merged = np.bincount(inverse.ravel(), weights=np.concatenate(counts)).astype(np.int64)
    return torch.cat(psis)[torch.from_numpy(first)], torch.from_numpy(merged)


# -- weighted k-means ----------------------------------------------------------------------------
@dataclass
class KMeansResult:
    centres: torch.Tensor  # (K, d) float32
    labels: torch.Tensor  # (n,) long: each point's nearest centre
    sq_dist: torch.Tensor  # (n,) float32: its squared distance
    objective: float  # sum of weight * squared distance
    iterations: int  # Lloyd updates made
    history: list[float]  # objective before each update, then the final one
    init: str  # the start used: k-means++ or random


KPP_MAX_WORK = 20_000_000  # k x points up to which the start is k-means++ (about a second)


def initial_centres(points: torch.Tensor, weights: torch.Tensor, k: int, seed: int,
                    init: str) -> tuple[torch.Tensor, str]:
    """k starting centres (K, d) and the start used.

    ``auto``: k-means++ (count-weighted, scikit-learn's) while k x points <= KPP_MAX_WORK,
    else ``random``: k distinct points drawn with probability proportional to their count.
    k-means++ is sequential in k (at K = 10,000 it alone takes longer than the whole fit),
    and with thousands of centres in a continuous cloud of points the random start is as
    good after a few Lloyd updates; with few, separated clusters k-means++ finds them all.
    """
    if init == "auto":
        init = "k-means++" if k * len(points) <= KPP_MAX_WORK else "random"
    if init == "k-means++":
        from sklearn.cluster import kmeans_plusplus

        _, index = kmeans_plusplus(points.cpu().numpy(), k, random_state=seed, n_local_trials=1,
                                   sample_weight=weights.cpu().double().numpy())
        start = torch.from_numpy(index).long()
    elif init == "random":
        gen = torch.Generator().manual_seed(seed)
        start = torch.multinomial(weights.cpu().double(), k, replacement=False, generator=gen)
    else:
        raise ValueError(f"init must be auto, k-means++ or random, not {init!r}")
    return points[start.to(points.device)].clone(), init


def kmeans(points: torch.Tensor, weights: torch.Tensor, k: int, seed: int = 0,
           max_iter: int = 50, tol: float = 1e-3, init: str = "auto", on_iter=None
           ) -> KMeansResult:
    """Weighted K-means (Lloyd) of points (n, d) with weights (n,) > 0, on points' device.

    Start: :func:`initial_centres`. Each update moves a centre to the weighted mean of its
    points, an empty one to the point with the largest weighted squared distance. Stops
    when the objective improves by less than ``tol`` of itself, or after ``max_iter``
    updates; the labels returned are those of the centres returned.
    """
    n = points.shape[0]
    if not 1 <= k <= n:
        raise ValueError(f"k={k} must be between 1 and the {n} points")
    points = points.float().contiguous()  # (n, d)
    w = weights.to(points.device, torch.float64)  # (n,)
    weighted = points.double() * w[:, None]  # (n, d): each point times its weight
    centres, init = initial_centres(points, weights, k, seed, init)  # (K, d)
    history: list[float] = []
    iterations = 0
    while True:
        labels, sq_dist = Projection(centres).nearest_index(points)  # (n,), (n,)
        objective = float((sq_dist.double() * w).sum())
        history.append(objective)
        if on_iter:
            on_iter(iterations, objective)
        converged = len(history) > 1 and history[-2] - objective <= tol * history[-2]
        if converged or iterations == max_iter:
            return KMeansResult(centres, labels, sq_dist, objective, iterations, history,
                                init)
        # the weighted mean of each cluster: (K, d) sums and (K,) weights, in float64
        sums = torch.zeros(k, points.shape[1], dtype=torch.float64, device=points.device)
        sums.index_add_(0, labels, weighted)
        mass = torch.zeros(k, dtype=torch.float64, device=points.device).index_add_(0, labels, w)
        empty = mass == 0
        centres = (sums / mass.clamp_min(1e-300)[:, None]).float()
        n_empty = int(empty.sum())
        if n_empty:  # re-seed empty clusters on the costliest points
            costliest = torch.topk(sq_dist.double() * w, n_empty).indices
            centres[empty] = points[costliest]
        iterations += 1


# -- the stage ---------------------------------------------------------------------------------
def fit_ranges(n_domains: int, per_domain: int, fit_samples: int) -> list[tuple[int, int]]:
    """Rows fitted on: the first fit_samples / M rows of each domain (the first domains
    take one more when it does not divide)."""
    if fit_samples >= n_domains * per_domain:
        return [(0, n_domains * per_domain)]
    base, extra = divmod(fit_samples, n_domains)
    ranges = []
    for d in range(n_domains):
        take = base + (1 if d < extra else 0)
        if take:
            ranges.append((d * per_domain, d * per_domain + take))
    return ranges


def stream(group, ranges: list[tuple[int, int]]) -> Iterator[dict]:
    for start, stop in ranges:
        yield from iter_batches(group, ROWS, start, stop, fields=FIELDS)


def check_lineage(ds: Artifact, sf: Artifact) -> Artifact:
    """Refuse an sf not trained on this dataset; return the vae it was trained on."""
    ref = sf.inputs.get("dataset")
    if ref is None:
        raise EscError(f"{sf.path}: the sf manifest names no dataset; the artifact is damaged")
    if ref["id"] != ds.id:
        raise EscError(f"{sf.path}: this sf was trained on dataset {ref['id'][:12]} "
                       f"({ref['path']}), not on {ds.path} ({ds.id[:12]}); pass that dataset "
                       "or train an sf on this one")
    vae = sf.input_artifact("vae")
    if vae.inputs.get("dataset", {}).get("id") != ds.id:
        raise EscError(f"{vae.path}: the vae of this sf was not trained on {ds.path}; "
                       "retrain the vae and sf on this dataset")
    return vae


def build_set(config: BuildSetConfig, dataset: Path | str, sf: Path | str,
              out: Path | None = None, device: str = "cpu", force: bool = False,
              quiet: bool = False) -> tuple[Artifact, bool]:
    """Run the stage; returns the artifact and whether it already existed (skipped)."""
    from esc_cli.base.device import resolve_device
    from esc_cli.pretrain.sf import load_sf

    config.validate()
    dev = resolve_device(device)
    ds = open_artifact(dataset, kind="dataset")
    sf_artifact = open_artifact(sf, kind="sf")
    vae_artifact = check_lineage(ds, sf_artifact)
    n_domains = int(ds.config["domains"])
    per_domain = int(ds.config["samples_per_domain"])
    fit_samples = _fit_samples(config, n_domains * per_domain)
    net = load_sf(sf_artifact, device=str(dev))
    resolved = {**asdict(config), "fit_samples": fit_samples, "latent_dim": int(net.latent_dim),
                "algorithm": "weighted lloyd on distinct pairs"}
    writer = ArtifactWriter("set", resolved, out=out, force=force, runtime={"device": str(dev)},
                            inputs={"dataset": ds, "sf": sf_artifact, "vae": vae_artifact})
    existing = writer.existing()
    if existing is not None:
        return existing, True
    with progress(quiet) as bar:
        prototypes, counts, metrics = _cluster(config, open_dataset(ds), net, dev,
                                               (n_domains, per_domain, fit_samples), bar)
    writer.metrics = metrics
    writer.shapes = {"prototypes": list(prototypes.shape), "counts": [config.k]}
    writer.dtypes = {"prototypes": "float32", "counts": "int64"}
    partial = writer.begin()
    save_file({"prototypes": prototypes, "counts": counts}, str(partial / SET_FILE))
    return writer.commit(), False


def _fit_samples(config: BuildSetConfig, n_samples: int) -> int:
    """The samples the clustering is fitted on (0: all, up to FIT_CAP), checked."""
    fit_samples = config.fit_samples or min(n_samples, FIT_CAP)
    if fit_samples > n_samples:
        raise EscError(f"--fit-samples {fit_samples}: the dataset holds only {n_samples} "
                       "samples; choose at most that (0 = all)")
    if config.k > fit_samples:
        raise EscError(f"--k {config.k}: larger than the {fit_samples} samples the clustering "
                       "is fitted on; choose a smaller --k or more --fit-samples")
    return fit_samples


def _psi_fn(net, dev):
    @torch.no_grad()
    def psi_fn(obs: np.ndarray, action: np.ndarray) -> torch.Tensor:
        # (U,7,7,3) uint8, (U,) -> (U, d) on dev, in slices that keep the MLP's memory small
        parts = [net.psi(torch.from_numpy(o).to(dev), torch.from_numpy(a).to(dev).long())
                 for o, a in zip(np.array_split(obs, max(1, len(obs) // 8192)),
                                 np.array_split(action, max(1, len(action) // 8192)),
                                 strict=True)]
        return torch.cat(parts)

    return psi_fn


def _cluster(config: BuildSetConfig, group, net, dev, sizes: tuple[int, int, int], bar):
    """psi of the fit samples' distinct pairs, k-means on them, then every sample's nearest
    prototype: (prototypes, counts, metrics)."""
    n_domains, per_domain, fit_samples = sizes
    n_samples = n_domains * per_domain
    psi_fn = _psi_fn(net, dev)
    t0 = time.perf_counter()
    task = bar.add_task("psi (fit)", total=fit_samples, status="")
    points, weights = distinct_psi(stream(group, fit_ranges(n_domains, per_domain, fit_samples)),
                                   psi_fn, on_rows=lambda n: bar.advance(task, n))
    if config.k > len(points):
        raise EscError(f"--k {config.k}: larger than the {len(points)} distinct (x, a) "
                       f"pairs among the {fit_samples} fit samples; choose --k at most "
                       f"{len(points)}")
    t_psi = time.perf_counter() - t0
    task = bar.add_task("k-means", total=config.max_iter, status="")
    result = kmeans(points.to(dev), weights, config.k, seed=config.seed,
                    max_iter=config.max_iter, tol=config.tol, init=config.init,
                    on_iter=lambda i, objective: bar.update(task, completed=i,
                                                            status=f"inertia {objective:.5g}"))
    bar.update(task, completed=config.max_iter)
    t_fit = time.perf_counter() - t0 - t_psi
    if fit_samples == n_samples:  # every sample is a fit sample: its label is already known
        counts = torch.zeros(config.k, dtype=torch.int64)
        counts.index_add_(0, result.labels.cpu(), weights)
        inertia = result.objective
    else:
        counts, inertia = _assign(group, n_samples, Projection(result.centres, device=dev),
                                  psi_fn, config.k, bar)
    seconds = {"seconds_psi": round(t_psi, 3), "seconds_fit": round(t_fit, 3),
               "seconds_assign": round(time.perf_counter() - t0 - t_psi - t_fit, 3)}
    return result.centres.cpu().contiguous(), counts, _set_metrics(
        counts, inertia, n_samples, result, len(points), seconds)


def _assign(group, n_samples: int, projection, psi_fn, k: int, bar) -> tuple[torch.Tensor, float]:
    """Every sample's nearest prototype: the counts (k,) and the total squared distance."""
    counts, inertia = torch.zeros(k, dtype=torch.int64), 0.0
    task = bar.add_task("assign", total=n_samples, status="")
    for batch in stream(group, [(0, n_samples)]):
        _, obs, action, c = distinct(batch)
        index, sq_dist = projection.nearest_index(psi_fn(obs, action))
        c = torch.from_numpy(c)
        counts.index_add_(0, index.cpu(), c)
        inertia += float((sq_dist.double().cpu() * c).sum())
        bar.advance(task, len(batch["action"]))
    return counts, inertia


def _set_metrics(counts, inertia: float, n_samples: int, result, distinct_pairs: int,
                 seconds: dict) -> dict:
    sizes = counts.double()
    return {
        "inertia": inertia,
        "inertia_per_sample": inertia / n_samples,
        "fit_inertia": result.objective,
        "empty_clusters": int((counts == 0).sum()),
        "cluster_size_min": int(counts.min()),
        "cluster_size_p10": float(sizes.quantile(0.1)),
        "cluster_size_median": float(sizes.median()),
        "cluster_size_p90": float(sizes.quantile(0.9)),
        "cluster_size_max": int(counts.max()),
        "samples_assigned": int(counts.sum()),
        "fit_distinct_pairs": distinct_pairs,
        "iterations": result.iterations,
        "init": result.init,
        **seconds,
    }


def load_set(set_artifact: Artifact | str | Path) -> tuple[torch.Tensor, torch.Tensor]:
    """The prototypes (N, d) float32 and counts (N,) int64 of a set artifact."""
    if not isinstance(set_artifact, Artifact):
        set_artifact = open_artifact(set_artifact, kind="set")
    if set_artifact.kind != "set":
        raise EscError(f"{set_artifact.path}: is a {set_artifact.kind} artifact, not a set")
    path = set_artifact.path / SET_FILE
    set_artifact.check_hash(SET_FILE)
    try:
        tensors = load_file(str(path))
        return tensors["prototypes"], tensors["counts"]
    except Exception as err:  # noqa: BLE001 - missing or damaged file
        raise damaged(set_artifact.path, f"{SET_FILE} cannot be read ({err})") from None
