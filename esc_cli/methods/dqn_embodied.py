"""``dqn-embodied``: Algorithm 2 of Jin, Zhang & Luo. Q(x, z) as DQN, plus V_proj(e), a value
over the embodied set's prototypes e = Pi(x, a), the nearest prototype to psi(x, a).

Per iteration, on one batch, both targets from the target nets:

    y      = r + gamma * V_proj(Pi(x', argmax_a' Q(x', a'; theta-)); w-)
    y_proj = r + gamma * max_a' Q(x', a'; theta-)

then an Adam step on (y - Q(x, a))^2 and one on (y_proj - V_proj(Pi(x, a)))^2. With the
protocol's n-step returns, r is the n-step sum and gamma is gamma^K.

Ablations and variants of ours (each default is Algorithm 2 exactly): ``v_input`` (V_proj
on psi itself), ``q_target_mix`` beta (Q bootstraps beta V_proj + (1 - beta) max Q, annealed
to 0 over ``q_target_mix_steps``), ``v_role`` (V_proj as a shaping potential, or ``none``,
the set-free control) and ``v_target`` (V_proj regresses the observed return).
The target functions take any leading shape: the tabular version in
:mod:`esc_cli.analysis.diagnose` uses them too.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from esc_cli.base.artifacts import EscError
from esc_cli.base.configfields import added
from esc_cli.base.seeding import V_PROJ_INIT
from esc_cli.methods.core import Setup, check_choice
from esc_cli.methods.dqn import DQN, DQNHyper, bootstrap_value, dqn_target
from esc_cli.pretrain.domains import N_ACTIONS
from esc_cli.rl.qnets import BatchedMLP, per_seed_loss
from esc_cli.rl.schedules import annealed
from esc_cli.rl.tables import sf_projector

V_INPUTS = ("prototype", "psi")
V_ROLES = ("bootstrap", "shaping", "none")
V_TARGETS = ("bootstrap", "return")  # what V_proj regresses onto (return: v_role=shaping only)


@dataclass(frozen=True)
class EmbodiedHyper(DQNHyper):
    """``dqn-embodied``: Q(x, z) plus V_proj(e) on the nearest prototype e = Pi(x, a)."""

    v_hidden: tuple[int, ...] = (256, 256)
    v_learning_rate: float = 2.5e-4
    # ablations (ours, not the paper's); the defaults are Algorithm 2 exactly
    v_input: str = "prototype"  # V_proj's input: Pi(x, a) (prototype) or psi(x, a) itself
    q_target_mix: float = 1.0  # beta: Q bootstraps beta * V_proj + (1 - beta) * max Q
    # variants of ours (the defaults are Algorithm 2 exactly)
    q_target_mix_steps: int = added(0)  # beta falls linearly to 0 by this step (0: constant)
    v_role: str = added("bootstrap")  # where V_proj enters Q's target: bootstrap, shaping, none
    # what V_proj regresses onto: bootstrap (its target from the target nets), or return (the
    # observed discounted return-to-go of the pair's own training episode; v_role=shaping only)
    v_target: str = added("bootstrap")

    def check(self) -> None:
        super().check()
        if self.q_target_mix_steps < 0:
            raise EscError(f"--hp q_target_mix_steps={self.q_target_mix_steps}: must be 0 "
                           "(constant beta) or more")
        check_choice("v_role", self.v_role, V_ROLES)
        if self.v_role == "shaping" and (self.q_target_mix != 1.0 or self.q_target_mix_steps):
            raise EscError("--hp v_role=shaping: Q's target is DQN's plus the shaping term, "
                           "so q_target_mix and q_target_mix_steps do not apply")
        check_choice("v_target", self.v_target, V_TARGETS)
        if self.v_target == "return" and self.v_role != "shaping":
            raise EscError("--hp v_target=return: only the shaping potential learns from "
                           "returns; add --hp v_role=shaping")
        check_choice("v_input", self.v_input, V_INPUTS)
        if not 0.0 <= self.q_target_mix <= 1.0:
            raise EscError(f"--hp q_target_mix={self.q_target_mix}: must be in [0, 1] (1 is "
                           "Algorithm 2, 0 is DQN's target)")


# -- Algorithm 2's two targets ---------------------------------------------------------------
def embodied_q_target(reward, terminated, q_next, next_protos, v_of_proto, gamma,
                      mix: float = 1.0, best=None):
    """Q's target r + gamma * V_proj(Pi(x', argmax_a' Q(x', a'))), from the target nets.

    q_next (..., 6) = Q_target(x', .); next_protos (..., 6) = the key of V_proj's input for
    every (x', a'): the prototype index of Pi(x', a') (or, with ``v_input=psi``, the pair's
    row of the psi table); ``v_of_proto`` maps keys (...) to V_proj's target value (...).
    ``mix`` beta: the bootstrap becomes beta V_proj(Pi(x', a*)) + (1 - beta) Q_target(x', a*);
    1 is Algorithm 2 and 0 DQN's target, each exactly. With ``best`` (Double DQN) a* is the
    online net's argmax."""
    if mix == 0.0:  # DQN's target, bit for bit (the annealed mix past its end)
        return dqn_target(reward, terminated, q_next, gamma, best)
    if best is None:
        best = q_next.argmax(dim=-1, keepdim=True)  # (..., 1): a* = argmax_a' Q_target(x', a')
    bootstrap = v_of_proto(next_protos.gather(-1, best).squeeze(-1))  # V_proj(Pi(x', a*))
    if mix != 1.0:  # Q_target(x', a*) is max_a' Q_target(x', a') when a* is its argmax
        bootstrap = mix * bootstrap + (1.0 - mix) * q_next.gather(-1, best).squeeze(-1)
    return reward + gamma * (1.0 - terminated) * bootstrap


def embodied_v_target(reward, terminated, q_next, gamma, best=None):
    """V_proj's target r + gamma * max_a' Q_target(x', a') (the DQN target)."""
    return dqn_target(reward, terminated, q_next, gamma, best)


# -- v_role=shaping (ours): V_proj as a potential ---------------------------------------------
def shaping_term(terminated, phi, phi_next, gamma):
    """F = gamma * Phi(x') - Phi(x), with Phi(x') = 0 at a termination (N, B): potential-based
    shaping (Ng et al. 1999), so the optimal policy is unchanged; with n-step returns gamma is
    gamma^k and x' is x_{t+k}, and F still telescopes along an episode."""
    return gamma * (1.0 - terminated) * phi_next - phi


def shaped_q_target(reward, terminated, q_next, phi, phi_next, gamma, best=None):
    """``v_role=shaping``: Q's target is DQN's plus F = gamma Phi(x') - Phi(x)."""
    return (dqn_target(reward, terminated, q_next, gamma, best)
            + shaping_term(terminated, phi, phi_next, gamma))


def shaped_v_target(reward, terminated, q_next, phi_next, gamma, best=None):
    """``v_role=shaping``: V_proj's target r + gamma (max_a' Q_target(x', a') + Phi(x')):
    Q learns the shaped value Q - Phi, so Phi(x') is added back and V_proj goes on learning
    the task's own value over prototypes."""
    return reward + gamma * (1.0 - terminated) * (bootstrap_value(q_next, best) + phi_next)


class DQNEmbodied(DQN):
    name = "dqn-embodied"
    rate = 620
    in_paper = True
    Hyper = EmbodiedHyper
    needs = ("set", "sf")
    cite = "Jin, Zhang & Luo, Algorithm 2 (the paper's method)"
    summary = "DQN whose target bootstraps from V_proj over the embodied set's prototypes"

    @classmethod
    def features(cls, hyper, pretrained) -> dict:
        if hyper.v_input == "psi":
            return {"psi": pretrained.sf}  # (B, 6, d): V_proj's input is psi itself
        return {"protos": sf_projector(pretrained.sf, pretrained.projection)}

    @classmethod
    def replay_returns(cls, hyper) -> bool:
        return hyper.v_target == "return"

    def __init__(self, hyper: EmbodiedHyper, setup: Setup):
        super().__init__(hyper, setup)
        self.prototypes = setup.pretrained.projection.prototypes  # (K, d)
        d = self.prototypes.shape[1]  # psi has the prototypes' size
        v_seeds = [s + V_PROJ_INIT for s in setup.seeds]  # a stream of its own per seed
        self.v = BatchedMLP(len(setup.seeds), [d, *hyper.v_hidden, 1], v_seeds, setup.precision)
        self.v_target = copy.deepcopy(self.v)
        self.v_opt = torch.optim.Adam(self.v.parameters(), lr=hyper.v_learning_rate, fused=True)

    def v_keys(self, rows: torch.Tensor) -> torch.Tensor:
        """Keys (..., 6) into :meth:`v_vectors` of view rows (...) for each action: the
        prototype index of Pi(x, a), or with ``v_input=psi`` the psi table's row x * 6 + a."""
        if self.hyper.v_input == "psi":
            return rows[..., None] * N_ACTIONS + torch.arange(N_ACTIONS)
        return self.views.values["protos"][rows]

    def v_vectors(self) -> torch.Tensor:
        """What V_proj's keys index: the prototypes (K, d), or with ``v_input=psi`` every
        seen view's psi(x, a) for the 6 actions, (V * 6, d), row view * 6 + a."""
        if self.hyper.v_input == "psi":
            return self.views.values["psi"].flatten(0, 1)
        return self.prototypes

    def batch(self, b: dict) -> dict:
        batch = super().batch(b)
        batch["protos"] = self.v_keys(b["obs"]).gather(-1, b["action"][..., None]).squeeze(-1)
        batch["next_protos"] = self.v_keys(b["next_obs"])  # (N, B, 6)
        if self.hyper.v_role == "shaping":  # Phi(x) needs all 6 pairs of x
            batch["protos_all"] = self.v_keys(b["obs"])  # (N, B, 6)
        if self.replay_returns(self.hyper):  # V_proj's target, and which rows have one yet
            batch["return_to_go"], batch["return_known"] = b["return_to_go"], b["return_known"]
        return batch

    def v_target_of_proto(self, index: torch.Tensor) -> torch.Tensor:
        """V_proj's target net on keys ``index`` (N, B) -> (N, B)."""
        return self.v_target(self.v_vectors()[index]).squeeze(-1)

    def potential(self, keys: torch.Tensor) -> torch.Tensor:
        """Phi(x) = max_a V_proj_target(Pi(x, a)) from the keys (N, B, 6) of x's 6 pairs."""
        n, b, _ = keys.shape
        values = self.v_target(self.v_vectors()[keys].reshape(n, b * N_ACTIONS, -1))
        return values.view(n, b, N_ACTIONS).max(dim=-1).values  # (N, B)

    def targets(self, batch: dict, step: int = 0):
        """Q's target and V_proj's, (N, B) each, from the target nets."""
        h, reward, terminated = self.hyper, batch["reward"], batch["terminated"]
        q_next, best, gamma = self.next_values(batch)
        if h.v_role == "shaping":
            phi, phi_next = self.potential(batch["protos_all"]), self.potential(
                batch["next_protos"])
            y_q = shaped_q_target(reward, terminated, q_next, phi, phi_next, gamma, best)
            if h.v_target == "return":  # the observed return-to-go: no bootstrap, no max
                return y_q, batch["return_to_go"]
            return y_q, shaped_v_target(reward, terminated, q_next, phi_next, gamma, best)
        v_of_proto = self.v_target_of_proto
        if h.v_role == "none":  # the control: V_proj's term replaced by 0
            v_of_proto = lambda keys: torch.zeros(keys.shape)  # noqa: E731
        mix = annealed(h.q_target_mix, h.q_target_mix_steps, step)
        y_q = embodied_q_target(reward, terminated, q_next, batch["next_protos"], v_of_proto,
                                gamma, mix, best)
        return y_q, embodied_v_target(reward, terminated, q_next, gamma, best)

    def update_second(self, batch: dict, target) -> dict[str, float]:
        """V_proj's Adam step on (y_proj - V_proj(Pi(x, a)))^2, after Q's."""
        e = self.v_vectors()[batch["protos"]]  # (N, B, d): Pi(x, a), or psi(x, a)
        v_loss = per_seed_loss(self.v(e).squeeze(-1), target, self.hyper.loss,
                               batch.get("return_known"))  # v_target=return: known rows
        self.step_net(self.v, self.v_opt, v_loss)
        return {"v_loss": v_loss.item() / len(batch["reward"])}

    def parts(self) -> dict:
        return super().parts() | {"v": self.v, "v_target": self.v_target, "v_opt": self.v_opt}

    def synced(self) -> list[tuple]:
        return super().synced() + [(self.v_target, self.v)]

    def weights(self) -> dict[str, torch.Tensor]:
        return super().weights() | {f"v_proj.{k}": v.detach().contiguous()
                                    for k, v in self.v.state_dict().items()}
