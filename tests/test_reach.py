"""P(reach), the resampled form of "reaches dqn's final in at most half of dqn's steps", on
hand-built curve sets whose probability is known."""

import numpy as np
import pytest

from esc_cli.analysis.stats import p_reach

STEPS = np.array([10, 20, 30, 40])  # half of the last step: 20


def test_an_arm_always_past_the_target_early_reaches_with_certainty():
    arm = np.array([[0.9, 0.9, 0.9, 0.9]] * 4)
    base = np.array([[0.0, 0.2, 0.4, 0.5]] * 4)
    assert p_reach(arm, base, STEPS, 2000, np.random.default_rng(0)) == 1.0


def test_an_arm_that_reaches_only_late_never_counts():
    arm = np.array([[0.0, 0.1, 0.9, 0.9]] * 4)  # past 0.5 at 30 > 20
    base = np.array([[0.0, 0.2, 0.4, 0.5]] * 4)
    assert p_reach(arm, base, STEPS, 2000, np.random.default_rng(0)) == 0.0


def test_the_probability_is_the_binomial_share_of_resamples():
    """base's final is 0.5 in every seed. The arm's two seeds are 1 and 0 at step 20 (0 before):
    a resample reaches 0.5 unless both draws are the 0 seed, so P(reach) = 1 - 1/4."""
    arm = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    base = np.full((3, 4), 0.5)
    got = p_reach(arm, base, STEPS, 20000, np.random.default_rng(1))
    assert got == pytest.approx(0.75, abs=0.01)


def test_three_of_four_seeds_needed_gives_the_binomial_tail():
    """Arm seeds at step 10: 1, 1, 0, 0; base final 0.75 everywhere: a resample of 4 reaches
    it with at least 3 ones, P = C(4,3)/16 + 1/16 = 5/16."""
    arm = np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0], [0.0, 0, 0, 0], [0.0, 0, 0, 0]])
    base = np.full((5, 4), 0.75)
    got = p_reach(arm, base, STEPS, 40000, np.random.default_rng(2))
    assert got == pytest.approx(5 / 16, abs=0.01)


def test_a_tie_counts_as_reached():
    arm = np.full((3, 4), 0.61)
    base = np.full((3, 4), 0.61)
    assert p_reach(arm, base, STEPS, 500, np.random.default_rng(0)) == 1.0
