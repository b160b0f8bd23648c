"""The report's curve figure keeps its legend inside the figure, whatever the labels' length."""

from __future__ import annotations

import numpy as np
import pytest

from esc_cli.analysis.report import MethodCurves
from esc_cli.analysis.reportplots import colour_of, curves_figure, legend_columns
from esc_cli.analysis.runlabels import METHOD_ORDER

STUDY_LABELS = [  # put-near's labels in studies/variants-verdict.toml's report
    "random", "dqn",
    "dqn-embodied[q_target_mix=0.5,q_target_mix_steps=50000]",
    "dqn-embodied[q_target_mix=0.5,q_target_mix_steps=50000,v_role=none]",
]


def method_curves(label: str, n_seeds: int = 3) -> MethodCurves:
    steps = np.arange(1, 6, dtype=np.int64) * 1000
    success = np.linspace(0.1, 0.9, 5)[None, :].repeat(n_seeds, axis=0)  # (n_seeds, 5)
    mean = success.mean(axis=0)
    return MethodCurves(method=label, runs=[], seeds=np.arange(n_seeds), steps=steps,
                        success=success,
                        stats={"mean": mean, "ci_low": mean - 0.05, "ci_high": mean + 0.05})


def test_legend_columns_fall_as_labels_grow():
    assert legend_columns(["dqn (16 seeds)", "er (16 seeds)"]) == 3
    assert legend_columns(["x" * 40]) == 2
    assert legend_columns(STUDY_LABELS) == 1
    assert legend_columns([]) == 3


@pytest.mark.parametrize("labels", [["dqn", "er", "dqn-vae", "dqn-no-text", "dqn-embodied"],
                                    ["W" * 37, "M" * 37, "dqn"],  # 47 with " (3 seeds)": 2
                                    STUDY_LABELS])
def test_the_legend_lies_inside_the_figure(labels):
    import matplotlib.pyplot as plt

    fig = curves_figure("put-near", {label: method_curves(label) for label in labels}, 0.5)
    try:
        fig.canvas.draw()
        legend = fig.legends[0].get_window_extent()
        figure = fig.bbox
        assert legend.x0 >= figure.x0 and legend.x1 <= figure.x1
        assert legend.y0 >= figure.y0 and legend.y1 <= figure.y1
    finally:
        plt.close(fig)


def test_the_methods_and_twelve_more_labels_get_distinct_colours():
    labels = list(METHOD_ORDER) + [f"dqn[bonus={k}]" for k in range(12)]
    colours = colour_of(dict.fromkeys(labels))
    assert len(set(colours.values())) == len(labels)
    assert colour_of({"dqn": None, "other": None})["dqn"] == colours["dqn"]  # dqn keeps its own
