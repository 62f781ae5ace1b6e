"""EmbCLIP policy: parameter groups, shapes, codebook simplex, GRU resets, dropout, frozen encoder."""

from __future__ import annotations

import typing

import pytest
import torch

from transfer.config import Bottleneck, ModelConfig
from transfer.learn.policy import GROUPS, EmbCLIPPolicy

BOTTLENECKS: tuple[str, ...] = typing.get_args(Bottleneck)
GOALS = ["Apple", "Bed", "Chair", "Sofa"]
T, B, A = 3, 2, 6


def _policy(bottleneck: str = "codebook", backbone: str = "random_cnn", **kw: typing.Any) -> EmbCLIPPolicy:
    torch.manual_seed(0)
    cfg = ModelConfig(bottleneck=bottleneck, backbone=backbone, hidden=32, codebook_size=16, topk=4, **kw)  # type: ignore[arg-type]
    return EmbCLIPPolicy(cfg, GOALS, n_actions=A, image_size=32)


def _inputs(p: EmbCLIPPolicy, t: int = T, b: int = B, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (t * b, 32, 32, 3), dtype=torch.uint8, generator=g)
    return {
        "feats": p.encode(rgb).view(t, b, -1, 7, 7),
        "goal": torch.randint(0, len(GOALS), (t, b), generator=g),
        "prev_action": torch.randint(0, A + 1, (t, b), generator=g),
        "hidden": torch.randn(b, p.cfg.hidden, generator=g),
        "masks": torch.ones(t, b),
    }


@pytest.mark.parametrize("backbone", ["random_cnn", "trained_cnn"])
@pytest.mark.parametrize("bottleneck", BOTTLENECKS)
def test_groups_partition_parameters(bottleneck: str, backbone: str) -> None:
    p = _policy(bottleneck, backbone)
    groups = p.parameter_groups()
    assert tuple(groups) == GROUPS
    names = [n for ns in groups.values() for n in ns]
    assert sorted(names) == sorted(n for n, _ in p.named_parameters())
    assert len(names) == len(set(names))
    assert all(n.startswith("backbone.") for n in groups["backbone"]) and groups["backbone"]
    params = dict(p.named_parameters())
    assert all(params[n].requires_grad == p.backbone.trainable for n in groups["backbone"])
    assert all(params[n].requires_grad for g in GROUPS[1:] for n in groups[g])
    assert {n.split(".")[0] for n in groups["policy"]} == {"gru", "actor", "critic"}
    expected_codebook = {"none": set(), "ae": {"ae_bottleneck"}}.get(bottleneck, {"codes", "upsample"})
    assert {n.split(".")[0] for n in groups["codebook"]} == expected_codebook


def test_default_embedding_is_1574() -> None:
    p = EmbCLIPPolicy(ModelConfig(backbone="random_cnn"), GOALS)
    assert p.embed_dim == 1574 and p.gru.input_size == 1574
    assert p.codes.shape == (256, 10) and p.upsample.out_features == 1574


@pytest.mark.parametrize("bottleneck", BOTTLENECKS)
def test_forward_shapes(bottleneck: str) -> None:
    p = _policy(bottleneck)
    out = p(**_inputs(p))
    assert out.logits.shape == (T, B, A) and out.value.shape == (T, B) and out.hidden.shape == (B, 32)
    if bottleneck in ("none", "ae"):
        assert out.probs is None
    else:
        assert out.probs is not None and out.probs.shape == (T, B, 16)
    inp = _inputs(p, t=1)
    step = p.act(inp["feats"][0], inp["goal"][0], inp["prev_action"][0], inp["hidden"], inp["masks"][0])
    assert step.logits.shape == (B, A) and step.value.shape == (B,) and step.hidden.shape == (B, 32)


@pytest.mark.parametrize("bottleneck", ["codebook", "codebook_nodropout", "codebook_topk", "codebook_visual"])
def test_code_probabilities_lie_on_the_simplex(bottleneck: str) -> None:
    p = _policy(bottleneck).train()  # probs are reported before dropout, even in training mode
    probs = p(**_inputs(p)).probs
    assert probs is not None
    assert (probs >= 0).all() and torch.allclose(probs.sum(-1), torch.ones(T, B), atol=1e-5)
    nonzero = (probs > 0).sum(-1)
    assert (nonzero == 4).all() if bottleneck == "codebook_topk" else (nonzero == 16).all()


def test_codebook_output_is_upsampled_convex_combination() -> None:
    p = _policy("codebook").eval()
    inp = _inputs(p)
    e_hat, probs = p.embed(inp["feats"].flatten(0, 1), inp["goal"].flatten(), inp["prev_action"].flatten())
    assert probs is not None
    h = probs @ p.codes  # (N, D): inside the convex hull of the codes
    assert torch.allclose(e_hat, p.upsample(h), atol=1e-5)
    # Ê - bias has rank at most D = code_dim: the bottleneck is real.
    assert torch.linalg.matrix_rank(e_hat - p.upsample.bias) <= p.cfg.code_dim


@pytest.mark.parametrize("bottleneck", ["none", "codebook", "ae"])
def test_gru_state_resets_at_episode_boundary(bottleneck: str) -> None:
    p = _policy(bottleneck).eval()
    inp = _inputs(p, t=5)
    inp["masks"][2, 0] = 0.0  # env 0 starts a new episode at step 2; env 1 runs on
    full = p(**inp)
    fresh = p(
        inp["feats"][2:, :1], inp["goal"][2:, :1], inp["prev_action"][2:, :1],
        torch.zeros(1, 32), torch.ones(3, 1),
    )  # fmt: skip
    assert torch.allclose(full.logits[2:, 0], fresh.logits[:, 0], atol=1e-6)
    assert torch.allclose(full.value[2:, 0], fresh.value[:, 0], atol=1e-6)
    no_reset = p(**{**inp, "masks": torch.ones(5, B)})
    # the hidden state matters
    assert not torch.allclose(no_reset.logits[2:, 0], fresh.logits[:, 0], atol=1e-6)
    assert torch.allclose(no_reset.logits[:, 1], full.logits[:, 1], atol=1e-6)  # env 1 unaffected


def test_sequence_forward_matches_stepwise_act() -> None:
    p = _policy("codebook").eval()
    inp = _inputs(p, t=6)
    inp["masks"][[1, 4], [0, 1]] = 0.0
    full = p(**inp)
    h = inp["hidden"]
    for t in range(6):
        step = p.act(inp["feats"][t], inp["goal"][t], inp["prev_action"][t], h, inp["masks"][t])
        assert torch.allclose(step.logits, full.logits[t], atol=1e-6)
        h = step.hidden
    assert torch.allclose(h, full.hidden, atol=1e-6)


def test_dropout_only_in_training_mode() -> None:
    p = _policy("codebook")
    inp = _inputs(p)
    p.train()
    assert not torch.equal(p(**inp).logits, p(**inp).logits)
    p.eval()
    assert torch.equal(p(**inp).logits, p(**inp).logits)
    q = _policy("codebook_nodropout").train()
    assert torch.equal(q(**inp).logits, q(**inp).logits)


def test_frozen_backbone_stays_eval_and_off_the_graph() -> None:
    p = _policy("codebook", "random_cnn").train()
    assert p.training and p.compressor.training and not p.backbone.training
    rgb = torch.zeros(2, 32, 32, 3, dtype=torch.uint8)
    assert not p.encode(rgb).requires_grad
    q = _policy("codebook", "trained_cnn").train()
    assert q.backbone.training and q.encode(rgb).requires_grad
    with pytest.raises(TypeError):
        p.encode(rgb.float())


def test_goal_names_key_the_embedding_rows() -> None:
    p = _policy()
    assert p.goal_names == GOALS and p.goal_embed.num_embeddings == len(GOALS)
    assert p.action_embed.num_embeddings == A + 1  # + "no previous action"
    with pytest.raises(ValueError):
        EmbCLIPPolicy(p.cfg, ["Bed", "Bed"])


def test_the_codebook_temperature_divides_the_code_scores_and_the_paper_is_one() -> None:
    from torch.nn import functional as F

    assert ModelConfig().codebook_temperature == 1.0  # the paper's softmax
    cfg = ModelConfig(backbone="random_cnn", hidden=16, codebook_temperature=0.25, codebook_dropout=0.0)
    torch.manual_seed(0)
    policy = EmbCLIPPolicy(cfg, ["Bed", "Sofa"], image_size=32).eval()
    x = torch.randn(5, policy.embed_dim)
    mixed, probs = policy._codebook(x)
    want = F.softmax(policy.scorer(x) * 4.0, dim=-1)
    torch.testing.assert_close(probs, want)
    torch.testing.assert_close(mixed, policy.upsample(want @ policy.codes))
    with pytest.raises(ValueError, match="codebook_temperature"):
        ModelConfig(codebook_temperature=0.0)
