"""finetune's TensorBoard scalars, as the run goes (:class:`RunLog`)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from esc_cli.base.tblog import ScalarLog
from esc_cli.rl.schedules import epsilon

if TYPE_CHECKING:
    from esc_cli.downstream.runner import Runner

LOG_EVERY = 250  # env steps (per seed) between TensorBoard points of the training curves


class RunLog:
    """finetune's TensorBoard scalars: every LOG_EVERY steps the losses, epsilon, env steps/s
    (all seeds, evaluations left out) and the mean return of the training episodes that ended
    since; at each evaluation the greedy success rate of every seed and their mean, and the
    mean evaluation return."""

    def __init__(self, runner: Runner, log: ScalarLog):
        self.runner, self.log = runner, log
        self.last = (runner.step, time.perf_counter(), runner.eval_seconds)

    def on_eval(self, step: int, success: np.ndarray, returns: np.ndarray) -> None:
        values = {f"eval/success_rate/seed_{s}": v
                  for s, v in zip(self.runner.seeds, success, strict=True)}
        values["eval/success_rate_mean"] = float(np.mean(success))
        values["eval/mean_return"] = float(np.mean(returns))
        self.log.scalars(step, values)

    def on_step(self, step: int, losses: dict) -> None:
        if step % LOG_EVERY and step != self.runner.config.steps:
            return
        runner = self.runner
        last_step, last_time, last_eval = self.last
        now = time.perf_counter()
        seconds = now - last_time - (runner.eval_seconds - last_eval)
        ended, runner.ended_returns = runner.ended_returns, []
        self.log.scalars(step, {
            **{f"loss/{k}": v for k, v in losses.items()},
            "train/epsilon": epsilon(runner.hyper, runner.config.steps, step - 1),
            "train/env_steps_per_s": ((step - last_step) * len(runner.seeds) / seconds
                                      if seconds > 0 else None),
            "train/episodic_return": float(np.mean(ended)) if ended else None,
            "train/episodes_ended": len(ended),
        })
        self.last = (step, now, runner.eval_seconds)
