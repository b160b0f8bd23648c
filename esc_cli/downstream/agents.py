"""The agents: DQN's and Algorithm 2's targets, and the batched Q (and V_proj) networks.

Algorithm 2 (dqn-embodied), per iteration on one batch, both targets from the target nets:
    y      = r + gamma * V_proj(Pi(x', argmax_a' Q(x', a'; theta-)); w-)
    y_proj = r + gamma * max_a' Q(x', a'; theta-)
then an Adam step on (y - Q(x, a))^2 and one on (y_proj - V_proj(Pi(x, a)))^2.
The target functions take any leading shape, so the tabular version in
:mod:`esc_cli.analysis.diagnose` uses them too.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING

import torch
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX

from esc_cli.downstream.hyper import annealed
from esc_cli.downstream.qnets import BatchedMLP, TextInput, per_seed_loss
from esc_cli.downstream.tables import ViewTable
from esc_cli.downstream.text import TEXT_DIM, TextTable
from esc_cli.pretrain.domains import N_ACTIONS, VIEW

if TYPE_CHECKING:
    from esc_cli.downstream.hyper import DQNHyper
    from esc_cli.downstream.pretrained import Pretrained


# -- targets (Algorithm 2 and DQN) -----------------------------------------------------------
# ``gamma`` is the bootstrap's discount: the float gamma for one-step targets, or (N, B)
# gamma^k for n-step ones (k <= n: the steps summed into ``reward`` before an episode's end).
# ``best`` (..., 1), if given, is the action whose value is bootstrapped (Double DQN: the
# online net's argmax); None is the target net's own argmax, i.e. max_a' Q_target(x', a').
def bootstrap_value(q_next, best=None):
    """Q_target(x', a*) (...): max_a' Q_target(x', a') without ``best``, else at ``best``."""
    if best is None:
        return q_next.max(dim=-1).values
    return q_next.gather(-1, best).squeeze(-1)


def dqn_target(reward, terminated, q_next, gamma, best=None):
    """r + gamma * max_a' Q_target(x', a'); reward, terminated (N, B), q_next (N, B, 6)."""
    return reward + gamma * (1.0 - terminated) * bootstrap_value(q_next, best)


def embodied_q_target(reward, terminated, q_next, next_protos, v_of_proto, gamma,
                      mix: float = 1.0, best=None):
    """Q's target r + gamma * V_proj(Pi(x', argmax_a' Q(x', a'))), from the target nets.

    q_next (..., 6) = Q_target(x', .); next_protos (..., 6) = the key of V_proj's input for
    every (x', a'): the prototype index of Pi(x', a') (or, with ``v_input=psi``, the pair's
    row of the psi table); ``v_of_proto`` maps keys (...) to V_proj's target value (...):
    the network on the key's vector online, a table lookup in diagnose.

    ``mix`` (the ``q_target_mix`` ablation, beta): the bootstrap becomes
    beta * V_proj(Pi(x', a*)) + (1 - beta) * max_a' Q_target(x', a'); 1 is Algorithm 2
    (exactly: the mix is not computed), 0 is DQN's target (exactly). With ``best`` (Double
    DQN) a* is the online net's argmax, and the mix's DQN part Q_target(x', a*).
    """
    if mix == 0.0:  # DQN's target, bit for bit (the annealed mix past its end)
        return dqn_target(reward, terminated, q_next, gamma, best)
    if best is None:
        best = q_next.argmax(dim=-1, keepdim=True)  # (..., 1): a* = argmax_a' Q_target(x', a')
    e_next = next_protos.gather(-1, best).squeeze(-1)  # (...): Pi(x', a*)
    bootstrap = v_of_proto(e_next)  # (...)
    if mix != 1.0:  # Q_target(x', a*) is max_a' Q_target(x', a') when a* is its argmax
        bootstrap = mix * bootstrap + (1.0 - mix) * q_next.gather(-1, best).squeeze(-1)
    return reward + gamma * (1.0 - terminated) * bootstrap


def embodied_v_target(reward, terminated, q_next, gamma, best=None):
    """V_proj's target r + gamma * max_a' Q_target(x', a') (the DQN target)."""
    return dqn_target(reward, terminated, q_next, gamma, best)


def shaping_term(terminated, phi, phi_next, gamma):
    """F = gamma * Phi(x') - Phi(x), with Phi(x') = 0 at a termination (N, B): potential-based
    shaping (Ng et al. 1999), so the optimal policy is unchanged; with n-step returns gamma is
    gamma^k and x' is x_{t+k}, and F still telescopes along an episode."""
    return gamma * (1.0 - terminated) * phi_next - phi


def shaped_q_target(reward, terminated, q_next, phi, phi_next, gamma, best=None):
    """``v_role=shaping`` (ours): Q's target is DQN's plus F = gamma Phi(x') - Phi(x)."""
    return (dqn_target(reward, terminated, q_next, gamma, best)
            + shaping_term(terminated, phi, phi_next, gamma))


def shaped_v_target(reward, terminated, q_next, phi_next, gamma, best=None):
    """``v_role=shaping``: V_proj's target r + gamma (max_a' Q_target(x', a') + Phi(x')).

    Q learns the shaped value Q(x, a) - Phi(x), so Phi(x') is added back: V_proj goes on
    learning the task's own value over prototypes, not the shaped one."""
    return reward + gamma * (1.0 - terminated) * (bootstrap_value(q_next, best) + phi_next)


# -- observation encodings -----------------------------------------------------------------
N_OBJECTS, N_COLORS, N_STATES = len(OBJECT_TO_IDX), len(COLOR_TO_IDX), len(STATE_TO_IDX)
ONEHOT_CELL = N_OBJECTS + N_COLORS + N_STATES  # 20 bits a cell, as OneHotPartialObsWrapper


CELL_OFFSETS = torch.tensor([0, N_OBJECTS, N_OBJECTS + N_COLORS])  # object, colour, state bits


def onehot_views(views: torch.Tensor) -> torch.Tensor:
    """MiniGrid's one-hot view (``OneHotPartialObsWrapper``), flattened: (..., 7, 7, 3)
    uint8 -> (..., 7 * 7 * 20) float32, each cell's object, colour and state bits. Set by
    one scatter of the 147 bit positions (3x faster than concatenated ``F.one_hot``s)."""
    cells = views.shape[-3] * views.shape[-2]
    bits = views.long().flatten(-3).unflatten(-1, (cells, 3)) + CELL_OFFSETS  # (..., 49, 3)
    bits = bits + torch.arange(cells).unsqueeze(-1) * ONEHOT_CELL  # each cell's own 20 bits
    out = torch.zeros(*views.shape[:-3], cells * ONEHOT_CELL)
    return out.scatter_(-1, bits.flatten(-2), 1.0)


# each channel's largest index (object, colour, state): ``scaled`` divides by these
CELL_MAX = torch.tensor([N_OBJECTS - 1, N_COLORS - 1, N_STATES - 1], dtype=torch.float32)


def encode_views(views: torch.Tensor, encoding: str) -> torch.Tensor:
    """Q's x from views (..., 7, 7, 3): the 147 raw cell values, those values divided by
    their channel's maximum (scaled, each in [0, 1]), or the one-hot bits."""
    if encoding == "onehot":
        return onehot_views(views)
    if encoding == "scaled":
        return (views.float() / CELL_MAX).flatten(-3)
    return views.flatten(-3).float()


def clip_grad_norm_per_seed(params, max_norm: float) -> None:
    """Scale each seed's gradient (slice s of every (N, ...) parameter) to a norm of at most
    ``max_norm``, seed by seed, so clipping one seed never touches another."""
    grads = [p.grad for p in params if p.grad is not None]
    norms = torch.stack([g.flatten(1).square().sum(dim=1) for g in grads]).sum(dim=0).sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)  # (N,)
    for g in grads:
        g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))


# -- the agent: batched networks and their inputs ----------------------------------------------
class Agent:
    """Q (and V_proj) over N seeds, plus how a batch of row ids becomes network inputs."""

    def __init__(self, method: str, hyper: DQNHyper, seeds: list[int], views: ViewTable,
                 texts: TextTable | None, pretrained: Pretrained, precision: str = "fp32"):
        self.method, self.hyper, self.views, self.texts = method, hyper, views, texts
        n = len(seeds)
        x_dim = VIEW * VIEW * (ONEHOT_CELL if hyper.obs_encoding == "onehot" else 3)
        if method == "dqn-vae":  # its x is phi_VAE(x), whatever obs_encoding says
            x_dim = int(views.values["phi"].shape[1])
        in_dim = x_dim + (TEXT_DIM if texts is not None else 0)
        # precision: the matmuls' (esc_cli.downstream.qnets); weights, Adam and targets stay float32
        self.q = BatchedMLP(n, [in_dim, *hyper.hidden, N_ACTIONS], seeds, precision)
        self.q_target = copy.deepcopy(self.q)
        self.q_opt = torch.optim.Adam(self.q.parameters(), lr=hyper.learning_rate, fused=True)
        self.prototypes = None
        if method == "dqn-embodied":
            self.prototypes = pretrained.projection.prototypes  # (K, d)
            d = self.prototypes.shape[1]  # psi has the prototypes' size
            v_seeds = [s + 7_919_000 for s in seeds]  # a stream of its own per seed
            self.v = BatchedMLP(n, [d, *hyper.v_hidden, 1], v_seeds, precision)
            self.v_target = copy.deepcopy(self.v)
            self.v_opt = torch.optim.Adam(self.v.parameters(), lr=hyper.v_learning_rate,
                                          fused=True)

    def inputs(self, obs_views: torch.Tensor | None, obs_ids: torch.Tensor | None,
               text_ids: torch.Tensor) -> torch.Tensor | TextInput:
        """Q's input (N, B, in): x (or phi_VAE(x)) then z, as a :class:`TextInput` (x and
        z's table rows) where there is text; obs ids or raw views (N, B, 7, 7, 3)."""
        if self.method == "dqn-vae":
            x = self.views.values["phi"][obs_ids]  # (N, B, d)
        else:
            views = obs_views if obs_views is not None else self.views.views[obs_ids]
            x = encode_views(views, self.hyper.obs_encoding)  # (N, B, 147) or (N, B, 980)
        if self.texts is None:
            return x
        return TextInput(x, text_ids, self.texts.vectors)  # (N, B, 147) and (N, B) ids

    def v_vectors(self) -> torch.Tensor:
        """What V_proj's keys index: the prototypes (K, d), or with ``v_input=psi`` every
        seen view's psi(x, a) for the 6 actions, (V * 6, d), row view * 6 + a."""
        if self.hyper.v_input == "psi":
            return self.views.values["psi"].flatten(0, 1)
        return self.prototypes

    def v_target_of_proto(self, index: torch.Tensor) -> torch.Tensor:
        """V_proj's target net on keys ``index`` (N, B) -> (N, B)."""
        return self.v_target(self.v_vectors()[index]).squeeze(-1)

    def sync_targets(self) -> None:
        self.q_target.load_state_dict(self.q.state_dict())
        self.q_target.weights_changed()
        if self.method == "dqn-embodied":
            self.v_target.load_state_dict(self.v.state_dict())
            self.v_target.weights_changed()

    def potential(self, keys: torch.Tensor) -> torch.Tensor:
        """Phi(x) = max_a V_proj_target(Pi(x, a)) from the keys (N, B, 6) of x's 6 pairs."""
        n, b, _ = keys.shape
        values = self.v_target(self.v_vectors()[keys].reshape(n, b * N_ACTIONS, -1))
        return values.view(n, b, N_ACTIONS).max(dim=-1).values  # (N, B)

    def targets(self, batch: dict, step: int = 0) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Q's target and (dqn-embodied) V_proj's, (N, B) each, from the target nets.

        ``batch["reward"]`` is the (n-step) reward sum and ``batch["discount"]``, when
        present, its bootstrap discount gamma^k (N, B); without it, gamma. ``step`` is the
        env step, for the annealed mix (``q_target_mix_steps``)."""
        h = self.hyper
        reward, terminated = batch["reward"], batch["terminated"]
        gamma = batch.get("discount", h.gamma)
        q_next = self.q_target(batch["next_input"])  # (N, B, 6)
        best = None
        if h.double:  # a* from the online net, its value from the target net
            best = self.q(batch["next_input"]).argmax(dim=-1, keepdim=True)  # (N, B, 1)
        if self.method != "dqn-embodied":
            return dqn_target(reward, terminated, q_next, gamma, best), None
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

    def _step(self, net, opt, loss) -> None:
        opt.zero_grad()
        loss.backward()
        if self.hyper.max_grad_norm > 0:
            clip_grad_norm_per_seed(list(net.parameters()), self.hyper.max_grad_norm)
        opt.step()
        net.weights_changed()

    def update(self, batch: dict, step: int = 0) -> dict[str, float]:
        """One iteration: both targets from the target nets, then Q's step, then V_proj's."""
        h = self.hyper
        reward, action = batch["reward"], batch["action"]
        with torch.no_grad():
            y_q, y_v = self.targets(batch, step)
        q_taken = self.q(batch["input"]).gather(-1, action[..., None]).squeeze(-1)  # (N, B)
        q_loss = per_seed_loss(q_taken, y_q, h.loss)
        self._step(self.q, self.q_opt, q_loss)
        losses = {"q_loss": q_loss.item() / len(reward)}
        if self.method == "dqn-embodied":
            e = self.v_vectors()[batch["protos"]]  # (N, B, d): Pi(x, a), or psi(x, a)
            v_loss = per_seed_loss(self.v(e).squeeze(-1), y_v, h.loss,
                                   batch.get("return_known"))  # v_target=return: known rows
            self._step(self.v, self.v_opt, v_loss)
            losses["v_loss"] = v_loss.item() / len(reward)
        return losses

    def state(self) -> dict:
        """Networks, target networks and optimisers (a checkpoint's agent part)."""
        parts = {"q": self.q, "q_target": self.q_target, "q_opt": self.q_opt}
        if self.method == "dqn-embodied":
            parts |= {"v": self.v, "v_target": self.v_target, "v_opt": self.v_opt}
        return {name: part.state_dict() for name, part in parts.items()}

    def load_state(self, state: dict) -> None:
        for name, part_state in state.items():
            getattr(self, name).load_state_dict(part_state)
        for name in state:
            if name in ("q", "q_target", "v", "v_target"):
                getattr(self, name).weights_changed()

    def weights(self) -> dict[str, torch.Tensor]:
        out = {f"q.{k}": v.detach().contiguous() for k, v in self.q.state_dict().items()}
        if self.method == "dqn-embodied":
            out |= {f"v_proj.{k}": v.detach().contiguous() for k, v in self.v.state_dict().items()}
        return out
