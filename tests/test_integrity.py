"""Integrity: files lists, esc verify, and damaged inputs refused by every stage that reads them.

Each test copies the tiny chain (dataset -> vae -> sf -> set, and a run) into its own
directory, with the manifests' input paths pointing at the copies, damages one piece, and
runs a real stage on it: one line, exit 2, nothing written.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from esc_cli.base.artifacts import file_hash, open_artifact
from esc_cli.base.verify import verify
from esc_cli.base.writer import ArtifactWriter
from esc_cli.cli import app

CHAIN = ("dataset", "vae", "sf", "set")
CHUNK = "data.zarr/obs/c/0/0/0/0"  # the tiny dataset's obs: one chunk


@pytest.fixture
def chain(tiny_set, tmp_path) -> dict[str, Path]:
    """Copies of the tiny chain whose lineage points at each other."""
    originals = {"set": tiny_set.path}
    originals["sf"] = tiny_set.input_artifact("sf").path
    originals["vae"] = tiny_set.input_artifact("vae").path
    originals["dataset"] = tiny_set.input_artifact("dataset").path
    copies = {kind: tmp_path / "chain" / kind for kind in CHAIN}
    for kind in CHAIN:
        shutil.copytree(originals[kind], copies[kind])
        manifest_path = copies[kind] / "manifest.json"
        manifest = json.loads(manifest_path.read_text())
        for name, ref in manifest["inputs"].items():  # paths are not part of the id
            ref["path"] = str(copies[name])
            ref["relpath"] = f"../{name}"
        manifest_path.write_text(json.dumps(manifest))
    return copies


def flip_byte(path: Path, at: float = 0.5) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * at)] ^= 0xFF
    path.write_bytes(bytes(data))


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def garbage(path: Path) -> None:
    path.write_bytes(b"\x07" * path.stat().st_size)


def edit_config(artifact: Path) -> None:
    manifest = json.loads((artifact / "manifest.json").read_text())
    first = next(iter(manifest["config"]))
    manifest["config"][first] = "edited by hand"
    (artifact / "manifest.json").write_text(json.dumps(manifest))


def invoke(*args):
    return CliRunner().invoke(app, [*map(str, args)])


# the stage commands that read each kind, on tiny sizes (paths filled in from the chain)
def stages(chain: dict[str, Path], out: Path) -> dict[str, list]:
    tiny_ft = ["--task", "put-near", "--seeds", "1", "--steps", "40", "--eval-every", "20",
               "--eval-episodes", "1", "--max-episode-steps", "20", "--hp",
               "learning_starts=10", "--hp", "hidden=8", "--out", out]
    return {
        "train-vae": ["train-vae", "--dataset", chain["dataset"], "--steps", "5",
                      "--batch-size", "32", "--hidden", "16", "--latent-dim", "4",
                      "--threads", "1", "--out", out],
        "train-sf": ["train-sf", "--dataset", chain["dataset"], "--vae", chain["vae"],
                     "--steps", "5", "--batch-size", "32", "--hidden", "16", "--threads", "1",
                     "--out", out],
        "build-set": ["build-set", "--dataset", chain["dataset"], "--sf", chain["sf"],
                      "--k", "4", "--max-iter", "2", "--out", out],
        "finetune dqn-embodied": ["finetune", "--method", "dqn-embodied", "--set",
                                  chain["set"], *tiny_ft],
        "finetune er": ["finetune", "--method", "er", "--set", chain["set"], *tiny_ft],
        "finetune dqn-vae": ["finetune", "--method", "dqn-vae", "--set", chain["set"],
                             *tiny_ft],
        "diagnose": ["diagnose", "--set", chain["set"], "--task", "put-near", "--episodes",
                     "2", "--replay-episodes", "3", "--max-episode-steps", "20", "--out", out],
    }


READERS = {  # which stages read each kind (directly or through the set's lineage)
    "dataset": ["train-vae", "train-sf", "build-set", "finetune er", "diagnose"],
    "vae": ["train-sf", "build-set", "finetune dqn-vae", "diagnose"],
    "sf": ["build-set", "finetune dqn-embodied", "diagnose"],
    "set": ["finetune dqn-embodied", "finetune er", "finetune dqn-vae", "diagnose"],
}
FILE = {"dataset": CHUNK, "vae": "model.safetensors", "sf": "model.safetensors",
        "set": "prototypes.safetensors"}


def assert_refused(result, text: str, out: Path, root: Path) -> None:
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert text in result.output, result.output
    assert "is damaged" in result.output and "esc verify" in result.output
    assert len(result.output.strip().splitlines()) <= 4  # one line, soft-wrapped
    assert not out.exists()
    assert not list(root.rglob(".*.partial")), "a partial directory was left behind"


@pytest.mark.parametrize(("kind", "stage"), [(k, s) for k, readers in READERS.items()
                                              for s in readers])
def test_a_truncated_file_is_refused_by_every_stage_that_reads_it(chain, tmp_path, kind,
                                                                  stage):
    truncate(chain[kind] / FILE[kind])
    out = tmp_path / "out"
    assert_refused(invoke(*stages(chain, out)[stage]), f"{FILE[kind]} has ", out, tmp_path)


@pytest.mark.parametrize("stage", READERS["dataset"])
def test_a_flipped_byte_in_a_chunk_fails_its_checksum_when_read(chain, tmp_path, stage):
    flip_byte(chain["dataset"] / CHUNK)
    out = tmp_path / "out"
    assert_refused(invoke(*stages(chain, out)[stage]), f"{CHUNK} fails its checksum", out,
                   tmp_path)


@pytest.mark.parametrize("kind", ["vae", "sf", "set"])
@pytest.mark.parametrize("damage", [flip_byte, garbage])
def test_damaged_weights_of_the_same_size_are_refused(chain, tmp_path, kind, damage):
    damage(chain[kind] / FILE[kind])
    out = tmp_path / "out"
    stage = {"vae": "train-sf", "sf": "diagnose", "set": "diagnose"}[kind]  # they load it
    assert_refused(invoke(*stages(chain, out)[stage]), f"{FILE[kind]} does not match its hash",
                   out, tmp_path)


@pytest.mark.parametrize("kind", CHAIN)
def test_a_hand_edited_manifest_is_refused(chain, tmp_path, kind):
    edit_config(chain[kind])
    out = tmp_path / "out"
    assert_refused(invoke(*stages(chain, out)["diagnose"]),
                   "manifest.json was edited: its id no longer matches", out, tmp_path)


@pytest.mark.parametrize("kind", CHAIN)
def test_a_listed_file_that_is_missing_is_refused(chain, tmp_path, kind):
    (chain[kind] / FILE[kind]).unlink()
    out = tmp_path / "out"
    assert_refused(invoke(*stages(chain, out)["diagnose"]), f"{FILE[kind]} is missing", out,
                   tmp_path)


def test_verify_inputs_finds_damage_the_cheap_checks_cannot(chain, tmp_path):
    """A same-size change to a chunk no stage has read yet: only the full hash sees it."""
    flip_byte(chain["dataset"] / "data.zarr/next_obs/c/0/0/0/0")
    out = tmp_path / "out"
    command = stages(chain, out)["finetune dqn-embodied"]  # never reads the dataset
    assert invoke(*command).exit_code == 0
    shutil.rmtree(out)
    assert_refused(invoke(*command, "--verify-inputs"),
                   "data.zarr/next_obs/c/0/0/0/0 is changed", out, tmp_path)


# -- esc verify ----------------------------------------------------------------------------
def test_manifests_list_every_file_with_size_and_hash(chain):
    for kind in CHAIN:
        art = open_artifact(chain[kind])
        files = art.manifest["files"]
        on_disk = sorted(p.relative_to(art.path).as_posix() for p in art.path.rglob("*")
                         if p.is_file() and p.name != "manifest.json")
        assert sorted(files) == on_disk
        for name, entry in files.items():
            assert entry["bytes"] == (art.path / name).stat().st_size
            assert entry["blake2b"] == file_hash(art.path / name)
    assert CHUNK in open_artifact(chain["dataset"]).manifest["files"]


def test_verify_ok_exits_0_with_a_table(chain):
    result = invoke("verify", chain["set"], "--inputs")
    assert result.exit_code == 0, result.output
    assert "every file matches" in result.output
    assert [r.kind for r in verify(chain["set"], inputs=True)] == ["set", "dataset", "sf",
                                                                  "vae"]


@pytest.mark.parametrize(("damage", "status"), [
    (lambda a: flip_byte(a / CHUNK), "changed"),
    (lambda a: (a / CHUNK).unlink(), "missing"),
    (lambda a: (a / "data.zarr" / "stray.bin").write_bytes(b"x"), "unexpected"),
    (edit_config, "edited"),
])
def test_verify_reports_changed_missing_unexpected_and_edited(chain, damage, status):
    damage(chain["dataset"])
    result = invoke("verify", chain["dataset"], "--json")
    assert result.exit_code == 1
    report = json.loads(result.stdout)
    assert not report["ok"]
    files = report["artifacts"][0]["files"]
    assert status in files.values()
    assert sum(s != "ok" for s in files.values()) == 1
    table = invoke("verify", chain["set"], "--inputs")  # found upstream too
    assert table.exit_code == 1 and status in table.output


def test_verify_of_an_artifact_without_a_files_list_is_one_line(tmp_path):
    writer = ArtifactWriter("set", {"k": 1}, out=tmp_path / "old")
    writer.begin()
    old = writer.commit()
    manifest = json.loads((old.path / "manifest.json").read_text())
    del manifest["files"]  # as written before esc listed files
    (old.path / "manifest.json").write_text(json.dumps(manifest))
    assert open_artifact(old.path).kind == "set"  # still readable
    result = invoke("verify", old.path)
    assert result.exit_code == 2 and "lists no files" in result.output
    assert len(result.output.strip().splitlines()) <= 2
