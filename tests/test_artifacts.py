"""The artifact store: content ids, atomic commit, checked reads."""

from __future__ import annotations

import json
import platform
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from esc_cli.base import machine
from esc_cli.base.artifacts import (
    SCHEMAS,
    EscError,
    artifact_id,
    default_out,
    open_artifact,
)
from esc_cli.base.writer import ArtifactWriter
from esc_cli.cli import app


def make(tmp_path, name="a", config=None, kind="dataset", inputs=None):
    writer = ArtifactWriter(kind, config or {"x": 1}, inputs=inputs or {}, out=tmp_path / name)
    partial = writer.begin()
    (partial / "data.bin").write_bytes(b"123")
    writer.metrics = {"loss": 0.5}
    return writer, writer.commit()


def test_id_hashes_kind_schema_config_and_inputs():
    base = artifact_id("vae", {"a": 1, "b": 2}, {"dataset": "x"})
    assert base == artifact_id("vae", {"b": 2, "a": 1}, {"dataset": "x"})  # key order
    assert base != artifact_id("sf", {"a": 1, "b": 2}, {"dataset": "x"})
    assert base != artifact_id("vae", {"a": 1, "b": 3}, {"dataset": "x"})
    assert base != artifact_id("vae", {"a": 1, "b": 2}, {"dataset": "y"})
    assert default_out("vae", base).parts[-2:] == ("vae", base[:12])


def test_runtime_options_do_not_change_the_id(tmp_path):
    a = ArtifactWriter("dataset", {"x": 1}, out=tmp_path / "a", runtime={"workers": 1})
    b = ArtifactWriter("dataset", {"x": 1}, out=tmp_path / "b", runtime={"workers": 2})
    assert a.id == b.id


def test_runtime_records_the_machine_beside_the_stages_keys(tmp_path):
    import torch

    writer = ArtifactWriter("dataset", {"x": 1}, out=tmp_path / "a", runtime={"workers": 3})
    writer.begin()
    runtime = writer.commit().manifest["runtime"]
    assert runtime["workers"] == 3
    assert runtime["cpu"] == machine.cpu_model() and runtime["cpu"]
    assert runtime["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert runtime["torch"] == torch.__version__
    # another machine's record is another runtime, the same id
    elsewhere = ArtifactWriter("dataset", {"x": 1}, out=tmp_path / "b",
                               runtime={"cpu": "Other CPU", "cpu_capability": "DEFAULT"})
    assert elsewhere.id == writer.id
    assert machine.cpu_of(elsewhere.manifest()) == "Other CPU (DEFAULT)"
    assert machine.cpu_of({"runtime": {"workers": 1}}) == machine.UNKNOWN
    assert machine.cpu_of({}) == machine.UNKNOWN


def test_cpu_model_reads_cpuinfo_and_falls_back_to_the_platform(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\n"
                    "model name\t: AMD EPYC  7763 64-Core Processor\nflags\t: avx2\n")
    assert machine.cpu_model(info) == "AMD EPYC 7763 64-Core Processor"
    info.write_text("processor\t: 0\nCPU part\t: 0xd0c\n")  # an ARM cpuinfo: no model name
    assert machine.cpu_model(info) == (platform.processor() or platform.machine() or "unknown")
    assert machine.cpu_model(tmp_path / "absent") == machine.cpu_model(info)


def test_commit_writes_manifest_and_renames_into_place(tmp_path):
    writer, artifact = make(tmp_path)
    assert not writer.partial.exists()
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    for key in ("kind", "schema", "id", "esc_version", "created", "config", "inputs", "metrics",
                "shapes", "dtypes"):
        assert key in manifest
    assert manifest["schema"] == SCHEMAS["dataset"] and manifest["bytes"] >= 3
    assert open_artifact(tmp_path / "a", kind="dataset").id == artifact.id


def test_unfinished_stage_has_no_artifact(tmp_path):
    writer = ArtifactWriter("dataset", {"x": 1}, out=tmp_path / "a")
    (writer.begin() / "half.bin").write_bytes(b"1")
    assert not (tmp_path / "a").exists()
    assert writer.resumable()
    assert not ArtifactWriter("dataset", {"x": 2}, out=tmp_path / "a").resumable()


def test_inputs_are_recorded_and_lineage_is_walked(tmp_path):
    _, dataset = make(tmp_path, "d")
    _, vae = make(tmp_path, "v", kind="vae", inputs={"dataset": dataset})
    assert vae.manifest["inputs"]["dataset"]["id"] == dataset.id
    assert open_artifact(vae.path).input_artifact("dataset").id == dataset.id
    with pytest.raises(EscError, match="no 'sf' input"):
        vae.input_artifact("sf")


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda p: (p / "manifest.json").unlink(), "no manifest.json"),
        (lambda p: (p / "manifest.json").write_text("{"), "not valid JSON"),
        (lambda p: (p / "manifest.json").write_text(json.dumps({"kind": "dataset"})), "lacks"),
    ],
)
def test_damaged_artifacts_are_refused(tmp_path, damage, message):
    _, artifact = make(tmp_path)
    damage(artifact.path)
    with pytest.raises(EscError, match=message):
        open_artifact(artifact.path)


def test_wrong_kind_and_schema_are_refused(tmp_path):
    _, artifact = make(tmp_path)
    with pytest.raises(EscError, match="is a dataset artifact, but a vae artifact is needed"):
        open_artifact(artifact.path, kind="vae")
    manifest = json.loads((artifact.path / "manifest.json").read_text())
    manifest["schema"] = 99
    (artifact.path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(EscError, match="schema 99"):
        open_artifact(artifact.path)


def test_out_with_same_id_is_skipped_other_is_refused(tmp_path):
    _, artifact = make(tmp_path)
    assert ArtifactWriter("dataset", {"x": 1}, out=artifact.path).existing().id == artifact.id
    assert ArtifactWriter("dataset", {"x": 1}, out=artifact.path, force=True).existing() is None
    with pytest.raises(EscError, match="already holds a dataset artifact"):
        ArtifactWriter("dataset", {"x": 2}, out=artifact.path).existing()


def test_force_replaces_in_place(tmp_path):
    _, first = make(tmp_path)
    writer = ArtifactWriter("dataset", {"x": 1}, out=first.path, force=True)
    (writer.begin() / "new.bin").write_bytes(b"9")
    writer.commit()
    assert sorted(p.name for p in first.path.iterdir()) == ["manifest.json", "new.bin"]
    assert [p.name for p in tmp_path.iterdir()] == ["a"]


def test_lineage_survives_a_change_of_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    dataset_writer = ArtifactWriter("dataset", {"x": 1}, out="d")
    dataset_writer.begin()
    dataset = dataset_writer.commit()  # made with a relative --out
    vae_writer = ArtifactWriter("vae", {"x": 1}, inputs={"dataset": dataset}, out="v")
    vae_writer.begin()
    vae_writer.commit()
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    vae = open_artifact(tmp_path / "v")
    assert vae.input_artifact("dataset").id == dataset.id


def test_an_input_through_a_symlink_keeps_the_links_relative_path(tmp_path):
    """A checkout whose pretrained/paper/dataset links to a disk elsewhere: the vae records
    the link's path, so a copy whose link points at another disk still finds its dataset."""
    _, dataset = make(tmp_path / "disk", "dataset")
    tree = tmp_path / "tree"
    tree.mkdir()
    (tree / "dataset").symlink_to(dataset.path)
    _, vae = make(tree, "vae", kind="vae", inputs={"dataset": open_artifact(tree / "dataset")})
    ref = vae.manifest["inputs"]["dataset"]
    assert ref["relpath"] == "../dataset"
    assert Path(ref["path"]) == dataset.path.resolve()
    manifest = json.loads((vae.path / "manifest.json").read_text())
    del manifest["inputs"]["dataset"]["path"]  # as shipped: no machine's absolute path
    (vae.path / "manifest.json").write_text(json.dumps(manifest))
    (tmp_path / "disk").rename(tmp_path / "other-disk")
    (tree / "dataset").unlink()
    (tree / "dataset").symlink_to(tmp_path / "other-disk" / "dataset")
    assert open_artifact(vae.path).input_artifact("dataset").id == dataset.id


# -- lineage that survives a move --------------------------------------------------------------
@pytest.fixture(scope="module")
def chain_root(tmp_path_factory):
    """A real dataset -> vae -> sf -> set chain under one directory, tiny sizes."""
    from esc_cli.pretrain.collect import CollectConfig, collect
    from esc_cli.pretrain.embodied_set import BuildSetConfig, build_set
    from esc_cli.pretrain.sf import SFConfig, train_sf
    from esc_cli.pretrain.vae import VAEConfig, train_vae

    root = tmp_path_factory.mktemp("tree") / "pipeline"
    ds, _ = collect(CollectConfig(domains=2, samples_per_domain=400, episode_length=40),
                    workers=1, out=root / "dataset", quiet=True)
    vae, _ = train_vae(VAEConfig(latent_dim=4, hidden=16, steps=5, batch_size=32,
                                 eval_per_domain=10), ds.path, out=root / "vae", quiet=True,
                       threads=1)
    sf, _ = train_sf(SFConfig(steps=5, batch_size=32, hidden=16, head_hidden=8,
                              eval_per_domain=10), ds.path, vae.path, out=root / "sf",
                     quiet=True, threads=1)
    build_set(BuildSetConfig(k=4, max_iter=2), ds.path, sf.path, out=root / "set", quiet=True)
    return root


def moved_copy(chain_root, tmp_path):
    moved = tmp_path / "elsewhere" / "copied-tree"
    shutil.copytree(chain_root, moved)
    return moved


FINETUNE = ["finetune", "--task", "put-near", "--seeds", "1", "--steps", "40",
            "--eval-every", "20", "--eval-episodes", "1", "--max-episode-steps", "20",
            "--hp", "learning_starts=10", "--hp", "hidden=8"]


def test_a_moved_tree_keeps_its_lineage(chain_root, tmp_path, monkeypatch):
    moved = moved_copy(chain_root, tmp_path)
    set_manifest = json.loads((moved / "set" / "manifest.json").read_text())
    assert set_manifest["inputs"]["sf"]["relpath"] == "../sf"
    renamed = chain_root.parent / "renamed"  # the original is gone: only relpaths can work
    chain_root.rename(renamed)
    try:
        monkeypatch.chdir(tmp_path)  # and run from another directory
        for method in ("dqn-embodied", "dqn-vae", "er"):
            result = CliRunner().invoke(app, [*FINETUNE, "--method", method, "--set",
                                              "elsewhere/copied-tree/set", "--out", method])
            assert result.exit_code == 0, result.output
        art = open_artifact(tmp_path / "er")
        assert Path(art.inputs["dataset"]["path"]) == (moved / "dataset").resolve()
        result = CliRunner().invoke(app, ["verify", str(moved / "set"), "--inputs"])
        assert result.exit_code == 0, result.output
        from rich.console import Console

        from esc_cli.base.console import summary_table

        wide = Console(width=400, record=True)
        wide.print(summary_table(open_artifact(moved / "set")))
        assert f"found at {moved / 'sf'}" in wide.export_text()
    finally:
        renamed.rename(chain_root)


def test_without_the_dataset_only_er_refuses(chain_root, tmp_path, monkeypatch):
    moved = moved_copy(chain_root, tmp_path)
    shutil.rmtree(moved / "dataset")
    renamed = chain_root.parent / "renamed"  # nor at the recorded absolute path
    chain_root.rename(renamed)
    try:
        monkeypatch.chdir(tmp_path)
        ok = CliRunner().invoke(app, [*FINETUNE, "--method", "dqn-embodied", "--set",
                                      str(moved / "set"), "--out", "emb"])
        assert ok.exit_code == 0, ok.output
        assert "dqn-embodied does not need it (er does)" in ok.output
        er = CliRunner().invoke(app, [*FINETUNE, "--method", "er", "--set",
                                      str(moved / "set"), "--out", "er"])
    finally:
        renamed.rename(chain_root)
    assert er.exit_code == 2 and "its dataset input" in er.output and "is not at" in er.output
    assert len(er.output.strip().splitlines()) <= 3 and not (tmp_path / "er").exists()
