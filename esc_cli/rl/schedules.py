"""Schedules over env steps: epsilon-greedy exploration and linearly annealed weights."""

from __future__ import annotations


def linear_schedule(start_e: float, end_e: float, duration: int, t: int) -> float:
    slope = (end_e - start_e) / duration
    return max(slope * t + start_e, end_e)


def epsilon(hyper, steps: int, t: int) -> float:
    """The exploration rate at global step ``t`` of a run of ``steps``: ``start_e`` falling
    linearly to ``end_e`` over ``exploration_fraction`` of the run."""
    return linear_schedule(hyper.start_e, hyper.end_e,
                           max(1, int(hyper.exploration_fraction * steps)), t)


def annealed(start: float, steps: int, t: int) -> float:
    """``start`` falling linearly to 0 by env step ``steps`` (0 ``steps``: constant)."""
    if steps == 0:
        return start
    return start * max(0.0, 1.0 - t / steps)
