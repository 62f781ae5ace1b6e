"""EmbCLIP policy with the paper's bottlenecks: none (EmbCLIP), codebook (EmbCLIP-Codebook), ablations.

    frame -> backbone (C x 7 x 7) -> compressor (32 x 7 x 7) [-> visual codebook]
          -> ++ goal embedding tiled over 7 x 7 -> combiner (32 x 7 x 7) -> flatten (1568)
          -> ++ previous-action embedding = E (1574) -> bottleneck -> GRU -> actor, critic

Parameters fall in four named groups (`GROUPS`) so that adaptation can freeze by group.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from domains.registry import domain_spec
from transfer.config import Config, ModelConfig
from transfer.learn.backbones import make_backbone
from transfer.learn.gru import masked_gru
from transfer.requests import GROUPS

MAP = 32 * 7 * 7  # flattened compressed / combined map, 1568 as in EmbCLIP
# Which group each top-level submodule belongs to; a parameter's group is its module's.
_GROUP_OF = {
    "backbone": "backbone",
    "compressor": "adaptation", "goal_embed": "adaptation", "action_embed": "adaptation",
    "combiner": "adaptation", "scorer": "scorer", "ae_encoder": "adaptation",
    "codes": "codebook", "upsample": "codebook", "ae_bottleneck": "codebook",
    "gru": "policy", "actor": "policy", "critic": "policy",
}  # fmt: skip


@dataclass
class PolicyOutput:
    logits: Tensor  # (T, B, A); (B, A) from act()
    value: Tensor  # (T, B); (B,) from act()
    hidden: Tensor  # (B, hidden), the GRU state after the last step
    probs: Tensor | None  # (T, B, K) code probabilities before dropout; None without a codebook
    # (T, B, E) the goal-conditioned embedding before the bottleneck (forward only)
    conditioned: Tensor | None = None


class EmbCLIPPolicy(nn.Module):
    def __init__(
        self, cfg: ModelConfig, goal_names: Sequence[str], n_actions: int = 6, image_size: int = 64
    ) -> None:
        super().__init__()
        if not goal_names or len(set(goal_names)) != len(goal_names):
            raise ValueError(f"goal_names must be non-empty and unique, got {list(goal_names)}")
        self.cfg, self.goal_names, self.n_actions = cfg, list(goal_names), n_actions
        self.backbone = make_backbone(cfg, image_size)
        c = self.backbone.out_channels
        # EmbCLIP's encoder: the compressor ends in a ReLU, the combiner does not.
        self.compressor = nn.Sequential(nn.Conv2d(c, 128, 1), nn.ReLU(), nn.Conv2d(128, 32, 1), nn.ReLU())
        self.goal_embed = nn.Embedding(len(self.goal_names), cfg.goal_dim)  # row i is goal_names[i]
        self.combiner = nn.Sequential(nn.Conv2d(32 + cfg.goal_dim, 128, 1), nn.ReLU(), nn.Conv2d(128, 32, 1))
        self.action_embed = nn.Embedding(n_actions + 1, cfg.action_dim)  # index n_actions: episode start
        self.embed_dim = MAP + cfg.action_dim  # E, 1574 by default

        b, k, d = cfg.bottleneck, cfg.codebook_size, cfg.code_dim
        if b.startswith("codebook"):
            width = MAP if b == "codebook_visual" else self.embed_dim  # what the codebook compresses
            self.scorer = nn.Sequential(nn.ReLU(), nn.Linear(width, k))  # phi, before the softmax
            self.codes = nn.Parameter(torch.randn(k, d))  # paper: codes initialised from a normal
            self.upsample = nn.Linear(d, width)
        elif b == "ae":  # EmbCLIP-AE: E -> 256 -> 10 -> E, ReLUs, no simplex
            self.ae_encoder = nn.Sequential(nn.Linear(self.embed_dim, k), nn.ReLU())
            self.ae_bottleneck = nn.Sequential(nn.Linear(k, d), nn.ReLU(), nn.Linear(d, self.embed_dim))
        self.dropout = 0.0 if b == "codebook_nodropout" else cfg.codebook_dropout

        self.gru = nn.GRU(self.embed_dim, cfg.hidden, num_layers=1)
        self.actor = nn.Linear(cfg.hidden, n_actions)
        self.critic = nn.Linear(cfg.hidden, 1)
        # AllenAct's init: orthogonal GRU and heads, zero biases, a small actor gain so the
        # first policy is close to uniform.
        for name, p in self.gru.named_parameters():
            if name.startswith("weight"):
                nn.init.orthogonal_(p)
            else:
                nn.init.zeros_(p)
        for head, gain in ((self.actor, 0.01), (self.critic, 1.0)):
            nn.init.orthogonal_(head.weight, gain=gain)
            nn.init.zeros_(head.bias)

    # ----- groups -------------------------------------------------------------------------
    def parameter_groups(self) -> dict[str, list[str]]:
        """Group -> parameter names; every parameter in exactly one of `GROUPS`."""
        groups: dict[str, list[str]] = {g: [] for g in GROUPS}
        for name, _ in self.named_parameters():
            groups[_GROUP_OF[name.split(".", 1)[0]]].append(name)
        return groups

    def train(self, mode: bool = True) -> EmbCLIPPolicy:
        # Backbone.train keeps a frozen encoder (its requires_grad, set by the freeze plan) in eval mode
        super().train(mode)
        return self

    # ----- encoding -----------------------------------------------------------------------
    def encode(self, rgb: Tensor) -> Tensor:
        """(N, H, W, 3) uint8 frames -> (N, C, 7, 7) float32 features."""
        if rgb.dtype != torch.uint8 or rgb.dim() != 4 or rgb.shape[-1] != 3:
            raise TypeError(f"encode wants (N, H, W, 3) uint8 frames, got {tuple(rgb.shape)} {rgb.dtype}")
        x = rgb.permute(0, 3, 1, 2).float().div_(255.0)
        # No graph through a frozen encoder (the freeze plan's requires_grad); a trainable one follows the caller's grad mode.
        with contextlib.nullcontext() if self.backbone.trainable else torch.no_grad():
            return self.backbone(x).float()

    def _codebook(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(N, W) -> upsampled convex combination of codes (N, W), probabilities (N, K) pre-dropout."""
        probs = F.softmax(self.scorer(x) / self.cfg.codebook_temperature, dim=-1)
        if self.cfg.bottleneck == "codebook_topk":  # keep the k largest, renormalise onto the simplex
            top = probs.topk(self.cfg.topk, dim=-1)
            probs = torch.zeros_like(probs).scatter(-1, top.indices, top.values)
            probs = probs / probs.sum(-1, keepdim=True)
        # Dropout on the probabilities is the paper's fix for codebook collapse (training only).
        dropped = F.dropout(probs, self.dropout, training=self.training)
        return self.upsample(dropped @ self.codes), probs

    def condition(self, feats: Tensor, goal: Tensor, prev_action: Tensor) -> tuple[Tensor, Tensor | None]:
        """(N, C, 7, 7), (N,), (N,) -> the goal-conditioned embedding (N, E) before the GRU's
        bottleneck, and the code probabilities (N, K) of the visual-only ablation's codebook or None."""
        n = feats.shape[0]
        v = self.compressor(feats)  # (N, 32, 7, 7)
        probs = None
        if (
            self.cfg.bottleneck == "codebook_visual"
        ):  # ablation: bottleneck the visual map alone, before the goal
            flat, probs = self._codebook(v.flatten(1))
            v = flat.view(n, 32, 7, 7)
        g = self.goal_embed(goal)[:, :, None, None].expand(-1, -1, *v.shape[-2:])  # tiled over 7 x 7
        return torch.cat(
            [self.combiner(torch.cat([v, g], dim=1)).flatten(1), self.action_embed(prev_action)], dim=1
        ), probs

    def _bottleneck(self, e: Tensor, probs: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """condition()'s output -> GRU input (N, E) and code probabilities (N, K) or None."""
        b = self.cfg.bottleneck
        if b in ("codebook", "codebook_nodropout", "codebook_topk"):
            return self._codebook(e)
        if b == "ae":
            return self.ae_bottleneck(self.ae_encoder(e)), probs
        return e, probs

    def embed(self, feats: Tensor, goal: Tensor, prev_action: Tensor) -> tuple[Tensor, Tensor | None]:
        """(N, C, 7, 7), (N,), (N,) -> GRU input (N, E) and code probabilities (N, K) or None."""
        return self._bottleneck(*self.condition(feats, goal, prev_action))

    def representations(self, feats: Tensor, goal: Tensor, prev_action: Tensor) -> dict[str, Tensor]:
        """(N, C, 7, 7), (N,), (N,) -> what the paper's analyses read, each (N, D): "E", the
        goal-conditioned embedding; "gru_input", what the GRU is fed (E itself for EmbCLIP, Ê for a
        codebook model); and for the codebook models "mix", the convex combination of the codes
        (K x code_dim) before it is upsampled, the compact space the codes themselves live in.
        Read in eval mode: the codebook's dropout is a training-time regulariser."""
        e, visual_probs = self.condition(feats, goal, prev_action)
        gru_input, probs = self._bottleneck(e, visual_probs)
        found = {"E": e, "gru_input": gru_input}
        if probs is not None and self.cfg.bottleneck in ("codebook", "codebook_nodropout", "codebook_topk"):
            found["mix"], found["probs"] = probs @ self.codes, probs
        return found

    # ----- recurrence ---------------------------------------------------------------------
    def forward(
        self, feats: Tensor, goal: Tensor, prev_action: Tensor, hidden: Tensor, masks: Tensor
    ) -> PolicyOutput:
        """feats (T, B, C, 7, 7), goal/prev_action (T, B) long, hidden (B, H), masks (T, B) float.

        masks[t, b] == 0 starts a new episode at step t: the state is multiplied by masks[t]
        before step t, so nothing flows across an episode boundary.
        """
        t_len, b = goal.shape
        conditioned, visual_probs = self.condition(feats.flatten(0, 1), goal.flatten(), prev_action.flatten())
        e, probs = self._bottleneck(conditioned, visual_probs)
        e = e.view(t_len, b, -1)
        # nn.GRU's parameters, our loop: masks applied inside, weight gradients in one product (transfer/learn/gru.py).
        x, h = masked_gru(self.gru, e, hidden, masks)  # (T, B, H), (B, H)
        return PolicyOutput(
            logits=self.actor(x),
            value=self.critic(x).squeeze(-1),
            hidden=h,
            probs=None if probs is None else probs.view(t_len, b, -1),
            conditioned=conditioned.view(t_len, b, -1),
        )

    def act(
        self, feats: Tensor, goal: Tensor, prev_action: Tensor, hidden: Tensor, masks: Tensor
    ) -> PolicyOutput:
        """One rollout step: feats (B, C, 7, 7), goal/prev_action/masks (B,); outputs lose the T axis."""
        out = self.forward(feats[None], goal[None], prev_action[None], hidden, masks[None])
        return PolicyOutput(
            out.logits[0], out.value[0], out.hidden, None if out.probs is None else out.probs[0]
        )

    def initial_hidden(self, batch: int) -> Tensor:
        """(B, hidden) zeros, on the policy's device."""
        return torch.zeros(batch, self.cfg.hidden, device=self.actor.weight.device)


def build_policy(cfg: Config) -> EmbCLIPPolicy:
    """A run's initial policy: the same seed gives the same initial parameters."""
    torch.manual_seed(cfg.run.seed)
    return EmbCLIPPolicy(
        cfg.model, domain_spec(cfg.domain.name).goal_categories, image_size=cfg.domain.resolution
    )
