"""The pre-trained pieces a downstream method needs, opened from ``--set`` through the
manifests' lineage: the set and its sf (dqn-embodied, and a count bonus over prototypes),
the vae (dqn-vae), the dataset (er); and, from ``--fb``, an fb artifact (dqn-fb)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from esc_cli.base.artifacts import Artifact, EscError, input_paths, open_artifact
from esc_cli.base.console import console
from esc_cli.methods.core import FLAG_PIECES, hyper_needs
from esc_cli.methods.registry import get_method
from esc_cli.rl.prior import needs_prior


@dataclass
class Pretrained:
    """The inputs a method needs, opened from ``--set`` through the manifests' lineage."""

    inputs: dict[str, Artifact] = field(default_factory=dict)
    vae: torch.nn.Module | None = None
    sf: torch.nn.Module | None = None
    projection: object | None = None  # esc_cli.pretrain.projection.Projection
    dataset: Artifact | None = None
    fb: torch.nn.Module | None = None  # esc_cli.pretrain.fbnets.FB, frozen
    idm: torch.nn.Module | None = None  # esc_cli.pretrain.idm.IDM, frozen (its encoder)


def open_pretrained(name: str, set_path: Path | None, hyper=None,
                    fb_path: str | Path | None = None,
                    idm_path: str | Path | None = None) -> Pretrained:
    """Check and open what method ``name`` (with ``hyper``) needs (its ``needs``, and what
    its --hp values add: :func:`esc_cli.methods.core.hyper_needs`); EscError (nothing
    written) on any problem."""
    method = get_method(name)
    needs = set(method.needs) | hyper_needs(hyper)
    pieces = Pretrained()
    for piece, path, opener in (("fb", fb_path, open_fb), ("idm", idm_path, open_idm)):
        if piece in needs:
            opened = opener(method.name, path)
            pieces.inputs |= opened.inputs
            setattr(pieces, piece, getattr(opened, piece))
        elif path is not None:
            console.print(f"[yellow]note:[/yellow] --method {method.name} does not use "
                          f"--{piece} {path}", highlight=False, soft_wrap=True)
    needs -= set(FLAG_PIECES)
    if not needs:
        return pieces
    if set_path is None:
        raise EscError(missing_set(method, hyper))
    set_art = open_artifact(set_path, kind="set")
    sf_art = set_art.input_artifact("sf")
    dataset_ref = sf_art.inputs.get("dataset")
    if "dataset" not in needs and dataset_ref and not input_paths(sf_art.path, dataset_ref):
        console.print(f"[yellow]note:[/yellow] the set's dataset ({dataset_ref['id'][:12]}) is "
                      f"not here; {method.name} does not need it (er does)", highlight=False,
                      soft_wrap=True)
    if "sf" in needs:
        from esc_cli.pretrain.embodied_set import load_set
        from esc_cli.pretrain.projection import Projection
        from esc_cli.pretrain.sf import load_sf

        prototypes, _ = load_set(set_art)
        pieces.sf = load_sf(sf_art, "cpu").eval()
        pieces.projection = Projection(torch.as_tensor(prototypes, dtype=torch.float32))
        pieces.inputs |= {"set": set_art, "sf": sf_art}
    if "vae" in needs:
        from esc_cli.pretrain.vae import load_vae

        vae_art = sf_art.input_artifact("vae")
        pieces.vae, pieces.inputs["vae"] = load_vae(vae_art, "cpu").eval(), vae_art
    if "dataset" in needs:
        pieces.dataset = pieces.inputs["dataset"] = sf_art.input_artifact("dataset")
    return pieces


def missing_set(method, hyper) -> str:
    """Why a run without --set cannot start: what needs the set's lineage."""
    if set(method.needs) - set(FLAG_PIECES):
        return (f"--method {method.name} needs --set: the path of a set artifact (esc "
                "build-set); the sf, vae and dataset are found through it")
    if needs_prior(hyper):
        return (f"--hp prior_ratio={hyper.prior_ratio:g} needs --set: the set whose dataset "
                "(through its sf) the prior rows come from")
    if hyper.bonus_over in ("e3b-vae", "e3b-random"):
        return (f"--hp bonus_over={hyper.bonus_over} needs --set: the set whose VAE (through "
                "its sf) embeds the views (e3b-random: its shape, at random weights)")
    return (f"--hp bonus_over={hyper.bonus_over} needs --set: the set whose prototypes the "
            "bonus counts over (bonus_over=view needs none)")


def open_fb(method: str, fb_path: str | Path | None) -> Pretrained:
    """The frozen F and B of ``--fb`` (an fb artifact, esc train-fb)."""
    if fb_path is None:
        raise EscError(f"--method {method} needs --fb: the path of an fb artifact (esc "
                       "train-fb; --steps 0 makes its untrained control)")
    from esc_cli.pretrain.fb import load_fb

    art = open_artifact(Path(fb_path), kind="fb")
    return Pretrained(inputs={"fb": art}, fb=load_fb(art, "cpu"))


def open_idm(method: str, idm_path: str | Path | None) -> Pretrained:
    """The frozen inverse-dynamics encoder of ``--idm`` (an idm artifact, esc train-idm)."""
    if idm_path is None:
        raise EscError("--hp bonus_over=e3b-idm needs --idm: the path of an idm artifact (esc "
                       "train-idm)")
    from esc_cli.pretrain.idm import load_idm

    art = open_artifact(Path(idm_path), kind="idm")
    return Pretrained(inputs={"idm": art}, idm=load_idm(art, "cpu"))
