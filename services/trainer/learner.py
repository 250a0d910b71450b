"""Gradient steps of the two training phases: behaviour cloning from labelled decisions, and discrete SAC with the
privileged attentive critic (docs/protocol.md §12; the update order of the reference: policy, target, critics,
temperature)."""

from __future__ import annotations

import copy
import ctypes
import ctypes.util
import math
import sys
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from services.trainer.config import SACConfig
from services.trainer.rollout import Decision_
from shared.policy.checkpoint import NetConfig
from shared.policy.gat import PolicyNet, QNet
from shared.policy.planner import greedy_mask
from shared.policy.records import collate
from shared.world.config import WorldConfig

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
"""glibc's mallopt parameters (malloc.h)."""


def retain_freed_memory(limit_bytes: int = 1 << 30) -> bool:
    """Let glibc keep freed memory for reuse instead of returning it to the kernel (allocations below `limit_bytes`
    come from the heap, which is trimmed only past `limit_bytes` of free memory at its top).

    By default every tensor over 32 MB is a fresh mmap, and the kernel zero-fills its pages on first touch at each
    gradient step; on a loaded 2-core machine that page-fault work costs more than the arithmetic of the gathers
    and activations it serves (`services/bench/learner_bench.py`: glibc vs retained). Outputs do not change. A
    no-op where the C library is not glibc.

    Returns:
        True if the setting was applied.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, limit_bytes)) and bool(mallopt(_M_TRIM_THRESHOLD, limit_bytes))


def policy_batch(items: list[Decision_], world: WorldConfig, net: NetConfig) -> dict[str, torch.Tensor]:
    """Collated policy inputs of decisions (Learnt-Greedy keeps only each slot's first heading)."""
    batch = collate([d.obs for d in items], [d.actions for d in items], world, edge_mask=False)
    if not net.use_headings:
        c = items[0].actions.bins.shape[1]
        batch["action_mask"] = greedy_mask(batch["action_mask"], c)
    return batch


def on_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """The batch's tensors on `device` (the same dict where that is the CPU they were built on)."""
    if device.type == "cpu":
        return batch
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def device_of(module: torch.nn.Module) -> torch.device:
    """The device of a network's parameters."""
    return next(module.parameters()).device


def bc_step(policy: PolicyNet, opt: torch.optim.Optimizer, items: list[Decision_], world: WorldConfig,
            net: NetConfig) -> float:
    """One behaviour-cloning step: negative log-likelihood of the teacher's actions (on the policy's device)."""
    device = device_of(policy)
    batch = on_device(policy_batch(items, world, net), device)
    k = batch["current_edge"].shape[1]
    c = items[0].actions.bins.shape[1]
    labels = torch.tensor([d.label for d in items], device=device)
    labels = torch.clamp(labels, max=k * c - 1)
    loss = F.nll_loss(policy(batch), labels)
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
    opt.step()
    return float(loss.detach())


@dataclass
class Transition:
    """One SAC transition of one agent."""

    now: Decision_
    nxt: Decision_ | None
    """The same agent's next decision; None at the end of the episode."""


CriticInputs = tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor]
"""(privileged batch, policy batch, agent indices, agent next indices, own position)."""


def _critic_inputs(items: list[Decision_], world: WorldConfig, net: NetConfig, n_agents: int,
                   device: torch.device | None = None) -> CriticInputs:
    """(privileged batch, policy batch, agent indices, agent next indices, own position), on `device` (CPU)."""
    device = device or torch.device("cpu")
    pol = policy_batch(items, world, net)
    k = pol["current_edge"].shape[1]
    views = [d.critic_view() for d in items]
    priv = collate([p for p, _, _ in views], [d.actions for d in items], world, k_size=k, edge_mask=False)
    team = torch.tensor(np.stack([t for _, t, _ in views]), dtype=torch.long, device=device)
    nxt = torch.tensor(np.stack([n for _, _, n in views]), dtype=torch.long, device=device)
    own = torch.tensor([d.agent for d in items], dtype=torch.long, device=device)
    return on_device(priv, device), on_device(pol, device), team, nxt, own


class SACLearner:
    """Policy, twin critics with hard-copied targets, and the temperature."""

    def __init__(self, policy: PolicyNet, net: NetConfig, cfg: SACConfig, world: WorldConfig, n_agents: int) -> None:
        """The critics and the temperature live on the policy's device."""
        self.policy, self.net, self.cfg, self.world, self.n_agents = policy, net, cfg, world, n_agents
        self.device = device_of(policy)
        self.q1 = QNet(7, net.dim, net.layers, net.heads, use_headings=net.use_headings).to(self.device)
        self.q2 = QNet(7, net.dim, net.layers, net.heads, use_headings=net.use_headings).to(self.device)
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.log_alpha = torch.tensor(cfg.log_alpha_init, requires_grad=True, device=self.device)
        self.opt_pi = torch.optim.Adam(policy.parameters(), lr=cfg.lr_policy)
        self.opt_q1 = torch.optim.Adam(self.q1.parameters(), lr=cfg.lr_q)
        self.opt_q2 = torch.optim.Adam(self.q2.parameters(), lr=cfg.lr_q)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=cfg.lr_alpha)
        self.iterations = 0

    def state_dict(self) -> dict:
        """Everything needed to resume."""
        return {k: getattr(self, k).state_dict() for k in ("q1", "q2", "q1_t", "q2_t", "opt_pi", "opt_q1", "opt_q2",
                                                            "opt_alpha")} | {"log_alpha": self.log_alpha.detach(),
                                                                               "iterations": self.iterations}

    def load_state_dict(self, state: dict) -> None:
        """Restore from `state_dict()`."""
        for k in ("q1", "q2", "q1_t", "q2_t", "opt_pi", "opt_q1", "opt_q2", "opt_alpha"):
            getattr(self, k).load_state_dict(state[k])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.iterations = int(state["iterations"])

    def update(self, batch: list[Transition]) -> dict[str, float]:
        """One SAC iteration on a batch of transitions."""
        cfg = self.cfg
        now = [t.now for t in batch]
        dev = self.device
        priv, pol, team, nxt_nodes, own = _critic_inputs(now, self.world, self.net, self.n_agents, dev)
        mask = pol["action_mask"]
        alpha = float(self.log_alpha.exp())
        # One forward per critic serves the policy loss (detached) and the critic loss below: the policy step does
        # not change the critics, and q1's step does not change q2, so these are the values the reference's
        # separate forward passes compute.
        q_all = [q(priv, pol["neighbor_best_headings"], mask, team, nxt_nodes, own) for q in (self.q1, self.q2)]
        q_now = torch.min(q_all[0], q_all[1]).detach()
        warming = self.iterations < cfg.critic_warmup
        logp = self.policy(pol)
        probs = logp.exp()
        safe_logp = torch.where(mask, logp, torch.zeros_like(logp))
        loss_pi = (probs * (alpha * safe_logp - q_now)).sum(dim=1).mean()
        if not warming:
            self.opt_pi.zero_grad()
            loss_pi.backward()
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip_policy)
            self.opt_pi.step()
        # targets with the updated policy
        rewards = torch.tensor([t.now.reward for t in batch], dtype=torch.float32, device=dev)
        dones = torch.tensor([float(t.nxt is None or t.now.done) for t in batch], device=dev)
        v_next = torch.zeros(len(batch), device=dev)
        following = [(i, t.nxt) for i, t in enumerate(batch) if t.nxt is not None and not t.now.done]
        live = [i for i, _ in following]
        if live:
            nxt = [d for _, d in following]
            p2, pol2, team2, nn2, own2 = _critic_inputs(nxt, self.world, self.net, self.n_agents, dev)
            with torch.no_grad():
                lp2 = self.policy(pol2)
                q2t = torch.min(self.q1_t(p2, pol2["neighbor_best_headings"], pol2["action_mask"], team2, nn2, own2),
                                self.q2_t(p2, pol2["neighbor_best_headings"], pol2["action_mask"], team2, nn2, own2))
                m2 = pol2["action_mask"]
                v = (lp2.exp() * (q2t - alpha * torch.where(m2, lp2, torch.zeros_like(lp2)))).sum(dim=1)
                v_next[live] = v
        y = rewards + cfg.gamma * (1.0 - dones) * v_next
        actions = torch.tensor([t.now.action for t in batch], dtype=torch.long, device=dev)[:, None]
        losses = {}
        for name, q_values, q, opt in (("q1", q_all[0], self.q1, self.opt_q1), ("q2", q_all[1], self.q2, self.opt_q2)):
            qa = q_values.gather(1, actions).squeeze(1)
            loss_q = F.mse_loss(qa, y)
            opt.zero_grad()
            loss_q.backward()
            torch.nn.utils.clip_grad_norm_(q.parameters(), cfg.grad_clip_q)
            opt.step()
            losses[name] = float(loss_q)
        neg_entropy = (probs.detach() * safe_logp.detach()).sum(dim=1)
        n_valid = mask.sum(dim=1).clamp(min=1).float()
        target = cfg.target_entropy_scale * torch.log(n_valid)
        loss_alpha = -(self.log_alpha * (neg_entropy + target)).mean()
        if not warming:
            self.opt_alpha.zero_grad()
            loss_alpha.backward()
            self.opt_alpha.step()
        self.iterations += 1
        if self.iterations % cfg.target_every == 0:
            self.q1_t.load_state_dict(self.q1.state_dict())
            self.q2_t.load_state_dict(self.q2.state_dict())
        return {"losses/policy": float(loss_pi), "losses/q1": losses["q1"], "losses/q2": losses["q2"],
                "losses/alpha": float(loss_alpha), "charts/alpha": math.exp(float(self.log_alpha)),
                "charts/entropy": float(-neg_entropy.mean())}
