"""The README's sweep table from diagnosis artifacts: python examples/sweep_table.py DIR ..."""

import argparse

from esc_cli.base.artifacts import open_artifact

COLUMNS = ("pairs", "prototypes_hit", "pairs_per_prototype_median", "distance_median_task",
           "distance_median_pretrain", "value_r2_prototype", "value_r2_pair",
           "offline_success_embodied", "offline_success_q", "offline_success_random_groups",
           "offline_success_identity")


def cell(value) -> str:
    if value is None:
        return "–"
    return f"{value:.3f}" if isinstance(value, float) else f"{value:,}"


def main(paths: list[str]) -> None:
    print("| set | " + " | ".join(COLUMNS) + " |")
    print("|---|" + "---:|" * len(COLUMNS))
    for path in paths:
        art = open_artifact(path, kind="diagnosis")
        name = art.path.name.removeprefix("diagnosis-")
        print(f"| {name} | " + " | ".join(cell(art.metrics[c]) for c in COLUMNS) + " |")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("diagnoses", nargs="+", help="esc diagnose --out directories")
    main(parser.parse_args().diagnoses)
