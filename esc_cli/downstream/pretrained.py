"""The pre-trained pieces a downstream method needs, opened from ``--set`` through the
manifests' lineage: the set and its sf (dqn-embodied, and a count bonus over prototypes),
the vae (dqn-vae), the dataset (er)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from esc_cli.base.artifacts import Artifact, EscError, input_paths, open_artifact
from esc_cli.base.console import console
from esc_cli.downstream.hyper import needs_counts_set

NEEDS_SET = ("dqn-embodied", "er", "dqn-vae")


@dataclass
class Pretrained:
    """The inputs a method needs, opened from ``--set`` through the manifests' lineage."""

    inputs: dict[str, Artifact] = field(default_factory=dict)
    vae: torch.nn.Module | None = None
    sf: torch.nn.Module | None = None
    projection: object | None = None  # esc_cli.pretrain.projection.Projection
    dataset: Artifact | None = None


def open_pretrained(method: str, set_path: Path | None, hyper=None) -> Pretrained:
    """Check and open what ``method`` (with ``hyper``) needs; EscError (nothing written) on
    any problem. A count bonus over prototypes (or as many random groups) needs the set's
    sf and prototypes whatever the method."""
    counts = needs_counts_set(hyper)
    if method not in NEEDS_SET and not counts:
        return Pretrained()
    if set_path is None and method not in NEEDS_SET:
        raise EscError(f"--hp bonus_over={hyper.bonus_over} needs --set: the set whose "
                       "prototypes the bonus counts over (bonus_over=view needs none)")
    if set_path is None:
        raise EscError(f"--method {method} needs --set: the path of a set artifact "
                       "(esc build-set); the sf, vae and dataset are found through it")
    set_art = open_artifact(set_path, kind="set")
    sf_art = set_art.input_artifact("sf")
    dataset_ref = sf_art.inputs.get("dataset")
    if method != "er" and dataset_ref and not input_paths(sf_art.path, dataset_ref):
        console.print(f"[yellow]note:[/yellow] the set's dataset ({dataset_ref['id'][:12]}) is "
                      f"not here; {method} does not need it (er does)", highlight=False,
                      soft_wrap=True)
    if method == "dqn-embodied" or counts:
        from esc_cli.pretrain.embodied_set import load_set
        from esc_cli.pretrain.projection import Projection
        from esc_cli.pretrain.sf import load_sf

        prototypes, _ = load_set(set_art)
        sf = load_sf(sf_art, "cpu").eval()
        projection = Projection(torch.as_tensor(prototypes, dtype=torch.float32))
        pieces = Pretrained({"set": set_art, "sf": sf_art}, sf=sf, projection=projection)
        if method not in NEEDS_SET or method == "dqn-embodied":
            return pieces
        other = open_pretrained(method, set_path)  # er's dataset, dqn-vae's vae, besides
        return Pretrained({**other.inputs, **pieces.inputs}, vae=other.vae, sf=sf,
                          projection=projection, dataset=other.dataset)
    if method == "dqn-vae":
        from esc_cli.pretrain.vae import load_vae

        vae_art = sf_art.input_artifact("vae")
        return Pretrained({"vae": vae_art}, vae=load_vae(vae_art, "cpu").eval())
    dataset = sf_art.input_artifact("dataset")  # er
    return Pretrained({"dataset": dataset}, dataset=dataset)


# -- the side-by-side run ----------------------------------------------------------------
