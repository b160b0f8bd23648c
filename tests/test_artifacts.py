"""The artifact store: content ids, atomic commit, checked reads."""

from __future__ import annotations

import json

import pytest

from esc_cli.artifacts import (
    SCHEMAS,
    ArtifactWriter,
    EscError,
    artifact_id,
    default_out,
    open_artifact,
)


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
