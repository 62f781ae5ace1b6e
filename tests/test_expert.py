"""The privileged expert bounds the task from above, the random agent from below."""

from __future__ import annotations

from transfer import api


def test_expert_is_near_perfect_on_25_val_episodes() -> None:
    # 16 px: visibility is judged on a fixed-size segmentation, so the expert acts as at any size.
    result = api.evaluate("pybullet-houses", "expert", "val", episodes=25, resolution=16)
    m = result.summary
    assert m["episodes"] == 25
    assert m["success_rate"] == 1.0
    assert m["spl"] >= 0.98 and m["sel"] >= 0.98
    assert m["invalid_action_pct"] == 0.0
    assert len({r.goal for r in result.records}) >= 8  # many goal categories, not one easy one


def test_expert_succeeds_at_any_resolution_on_train_houses() -> None:
    """Visibility is judged on a fixed-size segmentation, so a 16 px agent sees what a 128 px one does."""
    m = api.evaluate("pybullet-houses", "expert", "train", episodes=15, resolution=16, seed=40).summary
    assert m["success_rate"] == 1.0


def test_random_agent_rarely_succeeds() -> None:
    m = api.evaluate("pybullet-houses", "random", "val", episodes=20, resolution=16, seed=1).summary
    assert m["success_rate"] <= 0.05
    assert 0.1 < m["action_histogram"]["Done"] < 0.3  # uniform over 6 actions: about 1/6 per step
