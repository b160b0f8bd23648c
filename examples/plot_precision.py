"""fp32 against bf16: the two `esc eval` curves (mean and 95% bootstrap band) in one plot.

    esc eval --runs artifacts/online/dqn --out /tmp/ev-fp32
    esc eval --runs artifacts/online/dqn-bf16 --out /tmp/ev-bf16
    cp /tmp/ev-fp32/curves.csv results/precision/fp32-curves.csv   # and bf16 likewise
    python examples/plot_precision.py
"""

import argparse
import csv

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot(curves_dir: str, out: str) -> None:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name in ("fp32", "bf16"):
        with open(f"{curves_dir}/{name}-curves.csv") as file:
            rows = list(csv.DictReader(file))
        step = [int(r["step"]) for r in rows]
        ax.plot(step, [float(r["mean"]) for r in rows], label=f"dqn --precision {name}")
        ax.fill_between(step, [float(r["ci_low"]) for r in rows],
                        [float(r["ci_high"]) for r in rows], alpha=0.25)
    ax.set_xlabel("env steps per seed")
    ax.set_ylabel("greedy success rate")
    ax.set_title("put-near 6x6, 16 seeds, 95% bootstrap bands")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=120)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--curves", default="results/precision",
                        help="the folder holding fp32-curves.csv and bf16-curves.csv")
    parser.add_argument("--out", default="results/precision/curves.png")
    args = parser.parse_args()
    plot(args.curves, args.out)
