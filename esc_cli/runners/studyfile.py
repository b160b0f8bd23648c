"""The study file: one comparison (tasks × arms × seeds, on a set, one protocol) in TOML.

    name = "paper-verdict"
    set = "../pretrained/paper/set"   # relative to the file
    dir = "../results/paper-verdict"  # kept runs and reports (default: <name>/ beside the file)
    seeds = 16
    steps = 150000
    eval_every = 10000
    eval_episodes = 20

    [tasks.put-near]
    room_size = 6
    boxes = 1

    [tasks.goal]

    [arms.dqn]
    method = "dqn"

    [arms.mix]
    method = "dqn-embodied"
    hp = { q_target_mix = 0.5 }
    tasks = ["put-near"]              # the tasks this arm runs on (default: every task)

Keys (anything else is refused, named):

- top level: ``name``, ``set``, ``dir``, ``runs`` and ``reports`` (where under ``dir`` a
  kept run and a task's report go: ``runs/{task}/{arm}`` and ``{task}`` by default),
  ``tasks``, ``arms``, and the run options;
- the run options, at the top level, in a task or in an arm (an arm's win over its task's,
  a task's over the top level's; ``hp`` tables merge the same way): ``seeds``, ``steps``,
  ``eval_every``, ``eval_episodes``, ``eval_epsilon`` (a number or a list), ``seed``,
  ``precision``, ``protocol`` (expanded as ``esc finetune --protocol`` does), ``hp``
  (``--hp`` overrides; ``random``, which has no network, takes only its own arm's) and
  ``shards`` (below); an option left out takes ``esc finetune``'s default;
- a task (``[tasks.NAME]``): ``id`` (a registered MiniGrid/BabyAI id; default NAME itself),
  ``room_size``, ``boxes``, ``max_episode_steps``, and the run options;
- an arm (``[arms.NAME]``): ``method`` (required), ``tasks``, ``control`` (the arm, or list
  of arms, that removes what this arm adds: ``esc study report`` judges the arm against
  each beside dqn), ``set`` (the set this arm's runs read, relative to the file, in place
  of the study's: a control that reads no set keeps another study's runs by id), and the
  run options.

Each (task, arm) resolves to the :class:`~esc_cli.downstream.finetune.FinetuneConfig` that
``esc finetune`` would build from the same options, and to its run id, read from the set's
lineage without loading anything: the same file gives the same ids on any machine.

``shards = K`` (default 1) lets a (task, arm) of S seeds be trained as K runs of S / K
consecutive seeds each (its *shards*, ``seeds-A-B`` under the cell's directories), so a run
too long to finish at once is done in pieces that each do. A seed's curve does not depend
on which seeds train beside it, and ``esc eval`` pools runs of one config on disjoint seeds,
so the cell's report is the same experiment either way. The cell is complete when its whole
run is there (one run of S seeds: the layout of ``shards = 1``, so adding ``shards`` to an
arm keeps what is already complete) or when all K shards are; status lists the shards.

A program may run a study on pieces of its own (``esc pipeline`` runs its scale's study,
``studies/pipeline-<scale>.toml``, on the set it has just built): :func:`load_study`'s
``set_path``, ``dir`` and ``tasks`` replace the file's ``set``, ``dir`` and ``[tasks]``
(the paths relative to the working directory, not to the file), and are checked as the
file's are. ``runs`` may leave out ``{task}`` in a study of one task.
"""

from __future__ import annotations

import fnmatch
import os
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

from esc_cli.analysis.runlabels import run_label
from esc_cli.base.artifacts import Artifact, EscError, artifact_id, open_artifact
from esc_cli.downstream.protocol import DEFAULT_PROTOCOL, expand
from esc_cli.downstream.runconfig import FinetuneConfig, run_config
from esc_cli.envs import resolve_task
from esc_cli.methods.core import FLAG_PIECES, hyper_needs
from esc_cli.methods.registry import METHODS, get_method, make_hyper, needs_set
from esc_cli.rl.e3b import is_e3b
from esc_cli.rl.prior import needs_prior
from esc_cli.runners.studykeys import (
    REPORTS_TEMPLATE,
    RUN_OPTIONS,
    RUNS_TEMPLATE,
    TASK_OPTIONS,
    as_keys,
    check_keys,
)

WORK_ROOT = Path("artifacts") / "studies"  # full runs (with weights), while they run
# the run options FinetuneConfig takes as they are (the others are turned into its values)
AS_GIVEN = tuple(k for k in RUN_OPTIONS if k in {f.name for f in fields(FinetuneConfig)}
                 and k not in ("eval_epsilon", "protocol"))


@dataclass(frozen=True)
class Cell:
    """One run of the grid: a (task, arm) with its resolved config and id."""

    task: str
    arm: str
    config: FinetuneConfig
    run_config: dict  # the manifest config the id hashes
    id: str
    set_path: Path | None
    kept: Path  # where the finished run is kept without its weights
    work: Path  # where the full run trains (artifacts/studies/<name>/<task>/<arm>)
    part: str = ""  # a shard's name (seeds-A-B); "" for the cell's whole run
    shards: tuple[Cell, ...] = ()  # the cell's runs of a part of its seeds (shards > 1)

    @property
    def key(self) -> str:
        """task/arm, or task/arm/seeds-A-B for a shard: a run's name in the study."""
        return f"{self.task}/{self.arm}" + (f"/{self.part}" if self.part else "")


@dataclass(frozen=True)
class Study:
    file: Path
    name: str
    dir: Path
    tasks: tuple[str, ...]
    arms: tuple[str, ...]
    cells: tuple[Cell, ...]
    reports: str  # template of a task's report directory under dir (or --out)
    controls: dict[str, tuple[str, ...]] = field(default_factory=dict)  # arm -> its controls

    @property
    def work(self) -> Path:
        return WORK_ROOT / self.name

    def report_dir(self, task: str, out: Path | None = None) -> Path:
        return (out if out is not None else self.dir) / self.reports.format(task=task)

    def select(self, only: list[str] | None) -> list[Cell]:
        """The cells ``--only TASK/ARM ...`` picks (shell patterns allowed: goal/*), and
        those with a shard that ``TASK/ARM/seeds-A-B`` names (:func:`picks` tells which)."""
        if not only:
            return list(self.cells)
        picked = []
        for pattern in only:
            if "/" not in pattern:
                raise EscError(f"--only {pattern}: expected TASK/ARM, e.g. "
                               f"{self.cells[0].key}")
            found = [c for c in self.cells
                     if any(picks([pattern], run) for run in (c, *c.shards))]
            if not found:
                raise EscError(f"--only {pattern}: no such run in {self.file}; its runs: "
                               f"{', '.join(c.key for c in self.cells)}")
            picked += [c for c in found if c not in picked]
        return [c for c in self.cells if c in picked]  # the file's order


def picks(only: list[str] | None, cell: Cell) -> bool:
    """Whether ``--only`` names this run: its key, or (a shard) its arm's ``task/arm``."""
    keys = (cell.key, f"{cell.task}/{cell.arm}")
    return not only or any(fnmatch.fnmatchcase(key, p) for p in only for key in keys)


def load_study(file: Path, set_path: Path | None = None, dir: Path | None = None,
               tasks: dict | None = None) -> Study:
    """Read and check a study file; every problem is one EscError naming the file and key.

    ``set_path``, ``dir`` and ``tasks`` (a ``[tasks]`` table) replace the file's own."""
    return _load(file, set_path, dir, tasks)


def check_study(file: Path, dir: Path | None = None, tasks: dict | None = None) -> None:
    """Every check of :func:`load_study` but the set's, for a study whose set is still to be
    built (``esc pipeline`` checks its study before pre-training)."""
    _load(file, None, dir, tasks, set_pending=True)


def read_study(file: Path) -> dict:
    """The study file's TOML as it is, unchecked (one EscError if it is not TOML)."""
    file = Path(file)
    if not file.is_file():
        raise EscError(f"{file}: no such study file")
    try:
        return tomllib.loads(file.read_text())
    except tomllib.TOMLDecodeError as err:
        raise EscError(f"{file}: not valid TOML: {err}") from None
    except UnicodeDecodeError:
        raise EscError(f"{file}: not a text file; a study file is TOML") from None


def _load(file: Path, set_path: Path | None, dir: Path | None, tasks_override: dict | None,
          set_pending: bool = False) -> Study:
    file = Path(file)
    data = read_study(file)
    if tasks_override is not None:
        data["tasks"] = tasks_override

    def fail(where: str, what: str) -> EscError:
        return EscError(f"{file}: {where}: {what}")

    controls = check_keys(data, fail)
    name, tasks, arms = data["name"], data["tasks"], data["arms"]
    root = file.parent
    for table in (data, *tasks.values(), *arms.values()):  # fb, idm paths: from the file
        for key in FLAG_PIECES:
            if key in table:
                table[key] = os.path.normpath(root / table[key])
    study_dir = (Path(dir) if dir is not None
                 else Path(os.path.normpath(root / data.get("dir", name))))
    for task, table in tasks.items():  # the name first (a registered id takes no sizes)
        try:
            resolve_task(table.get("id", task))
            resolve_task(table.get("id", task), table.get("room_size"), table.get("boxes"),
                         table.get("max_episode_steps"))
        except EscError as err:
            raise fail(f"tasks.{task}", as_keys(str(err))) from None
    set_art = None if set_pending else _open_set(data, arms, root, set_path, fail)
    own_sets = {arm: _open_set_at(root / table["set"], f"arms.{arm}.set", fail)
                for arm, table in arms.items() if "set" in table}
    cells = _cells(data, study_dir, set_art, set_pending, fail, own_sets)
    return Study(file, name, study_dir, tuple(tasks), tuple(arms), cells,
                 data.get("reports", REPORTS_TEMPLATE), controls)


def _cells(data: dict, study_dir: Path, set_art: Artifact | None, set_pending: bool,
           fail, own_sets: dict[str, Artifact]) -> tuple[Cell, ...]:
    """Every (task, arm) of the file, in its order, with its shards; an arm with a set of
    its own (``own_sets``) reads that one."""
    tasks, arms, runs = data["tasks"], data["arms"], data.get("runs", RUNS_TEMPLATE)
    work = WORK_ROOT / data["name"]
    cells = []
    for task, task_table in tasks.items():
        labels: dict[str, str] = {}
        for arm, arm_table in arms.items():
            if task not in arm_table.get("tasks", tasks):
                continue
            kept, work_dir = study_dir / runs.format(task=task, arm=arm), work / task / arm
            arm_set = own_sets.get(arm, set_art)
            pending = set_pending and arm not in own_sets
            whole = _cell(data, task, task_table, arm, arm_table, arm_set, pending, fail)
            shards = tuple(
                Cell(task, arm, *part, kept=kept / name, work=work_dir / name, part=name)
                for name, part in _shards(data, task, task_table, arm, arm_table, whole[0],
                                          arm_set, pending, fail))
            cell = Cell(task, arm, *whole, kept=kept, work=work_dir, shards=shards)
            label = run_label(cell.run_config)
            if label in labels:
                raise fail(f"arms.{arm}", f"on {task}, its runs would be labelled {label}, as "
                           f"arms.{labels[label]}'s are; eval tells arms apart by method and "
                           "ablation options only, so give one of them another method or "
                           "ablation, or drop it")
            labels[label] = arm
            cells.append(cell)
    return tuple(cells)


def _open_set(data: dict, arms: dict, root: Path, set_path: Path | None,
              fail) -> Artifact | None:
    """The set, if an arm needs one: it must exist and pass open's checks, its sf with it."""
    needs = [a for a, t in arms.items() if needs_set(t["method"])]
    if not needs and "set" not in data and set_path is None:
        return None  # a cell whose count bonus needs the set refuses itself (_cell)
    if "set" not in data and set_path is None:
        raise fail("set", f"missing; arms.{needs[0]} ({arms[needs[0]]['method']}) needs a set "
                   "artifact (esc build-set): set = \"path/to/set\", relative to the file")
    return _open_set_at(Path(set_path) if set_path is not None else root / data["set"],
                        "set", fail)


def _open_set_at(path: Path, where: str, fail) -> Artifact:
    """The set at ``path``, its sf with it; a missing or damaged one fails at ``where``."""
    try:
        set_art = open_artifact(path, kind="set")
        set_art.input_artifact("sf")
    except EscError as err:
        raise fail(where, str(err)) from None
    return set_art


def _shards(data: dict, task: str, task_table: dict, arm: str, arm_table: dict,
            whole: FinetuneConfig, set_art: Artifact | None, set_pending: bool,
            fail) -> list[tuple[str, tuple]]:
    """(name, (config, run config, id, set path)) of each shard of a (task, arm) whose
    ``shards`` is above 1: consecutive seeds, ``whole.seeds / shards`` each."""
    layers = (data, task_table, arm_table)
    count = next((layer["shards"] for layer in reversed(layers) if "shards" in layer), 1)
    if count < 1 or whole.seeds % count:
        raise fail(f"{task}/{arm}", f"shards = {count}: must be at least 1 and divide its "
                   f"{whole.seeds} seeds")
    if count == 1:
        return []
    size = whole.seeds // count
    parts = []
    for k in range(count):
        first = whole.seed + k * size
        own = {"seed": first, "seeds": size}  # the shard's seeds win over every layer's
        parts.append((f"seeds-{first}-{first + size - 1}",
                      _cell(data, task, task_table, arm, arm_table, set_art, set_pending,
                            fail, own)))
    return parts


def _cell(data: dict, task: str, task_table: dict, arm: str, arm_table: dict,
          set_art: Artifact | None, set_pending: bool, fail, own: dict | None = None) -> tuple:
    """(config, run config, id, set path) of one (task, arm), ``own`` options over the
    file's (a shard's seeds); no id (``""``) while the set is still to be built."""
    layers = (data, task_table, arm_table, own or {})
    options = {k: v for layer in layers for k, v in layer.items() if k in RUN_OPTIONS}
    method = arm_table["method"]
    # random has no network: the hp every arm shares (top level, task) are not its own
    shared = () if not (method in METHODS and METHODS[method].learns) else (data, task_table)
    hp = {k: _hp_text(v) for layer in (*shared, arm_table) for k, v in layer.get("hp", {}).items()}
    try:
        config = _finetune_config(task_table.get("id", task), task_table, method, options, hp)
        config.validate()
        spec = resolve_task(config.task, config.room_size, config.boxes,
                            config.max_episode_steps)
        hyper = make_hyper(method, config.hyper)
        manifest_config = run_config(config, spec, hyper, flag_inputs(method, hyper, config))
    except EscError as err:
        raise fail(f"{task}/{arm}", as_keys(str(err))) from None
    uses_set = needs_set(method) or bool(hyper_needs(hyper) - set(FLAG_PIECES))
    if uses_set and set_art is None and not set_pending:
        what = (f"hp prior_ratio = {hyper.prior_ratio:g} draws from a set's dataset"
                if needs_prior(hyper) else
                f"hp bonus_over = \"{hyper.bonus_over}\" embeds views with a set's VAE"
                if is_e3b(hyper) else
                f"hp bonus_over = \"{hyper.bonus_over}\" counts over a set's prototypes")
        raise fail(f"{task}/{arm}", f"{what}: give the study a set = \"path/to/set\"")
    set_path = set_art.path if set_art is not None and uses_set else None
    try:
        ids = {} if set_pending else input_ids(method, set_art, hyper, config.fb, config.idm)
    except EscError as err:
        raise fail(f"{task}/{arm}", as_keys(str(err))) from None
    run_id = "" if set_pending else artifact_id("run", manifest_config, ids)
    return config, manifest_config, run_id, set_path


def _finetune_config(task: str, task_table: dict, method: str, options: dict,
                     hp: dict) -> FinetuneConfig:
    """The config ``esc finetune`` builds from the same options (``protocol`` expanded)."""
    given = options.get("eval_epsilon")
    epsilons = None if given is None else tuple(
        float(e) for e in (given if isinstance(given, list) else [given]))
    epsilons, hyper = expand(options.get("protocol"), method, epsilons, hp)
    return FinetuneConfig(
        task=task, method=method, **{k: options[k] for k in AS_GIVEN if k in options},
        **{k: task_table.get(k) for k in TASK_OPTIONS if k != "id"}, hyper=hyper,
        eval_epsilon=epsilons[0] if len(epsilons) == 1 else epsilons,
        protocol=options.get("protocol") or DEFAULT_PROTOCOL)


def _hp_text(value):
    """An hp value as ``--hp`` gives it (text), so make_hyper parses it alike: 8.5 for an
    integer is refused, not truncated; a list is a tuple's ``256,256``."""
    if isinstance(value, list):
        return ",".join(str(v) for v in value)
    return str(value).lower() if isinstance(value, bool) else str(value)


def flag_inputs(method: str, hyper, config: FinetuneConfig) -> dict[str, Artifact]:
    """The inputs given by their own flags (--fb, --idm) that the run needs, opened."""
    needs = (set(get_method(method).needs) | hyper_needs(hyper)) & set(FLAG_PIECES)
    return {piece: open_artifact(Path(getattr(config, piece)), kind=piece)
            for piece in needs if getattr(config, piece) is not None}


def input_ids(method: str, set_art: Artifact | None, hyper=None, fb: str | None = None,
              idm: str | None = None) -> dict[str, str]:
    """The input ids a run of ``method`` (with ``hyper``) records (as
    :func:`esc_cli.downstream.pretrained.open_pretrained` opens them), read from the set's
    lineage: the vae and dataset need not be here. A count bonus over prototypes (or as many
    random groups) adds the set and its sf, whatever the method; dqn-fb's ``fb`` is its own."""
    needs = set(get_method(method).needs) | hyper_needs(hyper)
    ids = {}
    for piece, path in (("fb", fb), ("idm", idm)):
        if piece in needs:
            if path is None:
                raise EscError(f"{method} needs --{piece}: the path of an {piece} artifact "
                               f"(esc train-{piece})")
            ids[piece] = open_artifact(Path(path), kind=piece).id
    needs -= set(FLAG_PIECES)
    if not needs:
        return ids
    sf = set_art.input_artifact("sf")
    ids |= {"set": set_art.id, "sf": sf.id} if "sf" in needs else {}
    return ids | {piece: sf.inputs[piece]["id"] for piece in ("vae", "dataset") if piece in needs}
