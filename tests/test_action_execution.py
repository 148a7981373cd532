"""How `select_action` plays the predicted chunks: `n_action_steps` of each chunk from a queue, or
ACT-style temporal ensembling (`temporal_ensemble_coeff`, LeRobot's `ACTTemporalEnsembler`).

The chunks are controlled: `predict_action_chunk` is replaced by one that returns a known chunk per
call, so the played actions can be compared with a hand computation.
"""

from __future__ import annotations

import math

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_policy

from modattn_train.configuration_modattn import ModAttnConfig
from modattn_train.synthetic import make_synthetic_dataset

CHUNK = 4
ACTION_DIM = 7


@pytest.fixture(scope="module")
def meta(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn_exec") / "ds"
    return make_synthetic_dataset(root, episodes=1, frames=4, image_size=32, state_dim=8, use_videos=False).meta


def chunk_of_call(t: int, b: int = 2) -> torch.Tensor:
    """(b, CHUNK, ACTION_DIM): the chunk predicted at step t; entry i (the action for step t + i) is
    100 t + i, plus 1000 for the second sample and 0.1 * the action dimension."""
    i = torch.arange(CHUNK, dtype=torch.float32).view(1, CHUNK, 1)
    d = torch.arange(ACTION_DIM, dtype=torch.float32).view(1, 1, ACTION_DIM)
    s = torch.arange(b, dtype=torch.float32).view(b, 1, 1)
    return 100.0 * t + i + 0.1 * d + 1000.0 * s


class Controlled:
    """Stands in for `predict_action_chunk`: call number k returns `chunk_of_call(k)`."""

    def __init__(self):
        self.calls = 0

    def __call__(self, batch):
        out = chunk_of_call(self.calls)
        self.calls += 1
        return out


def _policy(meta, monkeypatch, **kw):
    policy = make_policy(ModAttnConfig(device="cpu", chunk_size=CHUNK, **kw), ds_meta=meta)
    fake = Controlled()
    monkeypatch.setattr(policy, "predict_action_chunk", fake)
    return policy, fake


def ensembled(t: int, coeff: float, start: int = 0) -> torch.Tensor:
    """By hand: the action for step t is the average of the predictions for t of the chunks made at
    steps s = max(start, t - CHUNK + 1) .. t, the j-th oldest weighted exp(-coeff * j)."""
    chunks = range(max(start, t - CHUNK + 1), t + 1)
    weights = [math.exp(-coeff * j) for j in range(len(chunks))]
    total = sum(w * chunk_of_call(s)[:, t - s] for w, s in zip(weights, chunks, strict=True))
    return total / sum(weights)


@pytest.mark.parametrize("coeff", [0.01, 0.5, -0.3])
def test_temporal_ensembling_averages_the_overlapping_chunks(meta, monkeypatch, coeff):
    policy, fake = _policy(meta, monkeypatch, temporal_ensemble_coeff=coeff, n_action_steps=1)
    policy.reset()
    for t in range(3 * CHUNK):
        action = policy.select_action({})
        assert action.shape == (2, ACTION_DIM)
        assert torch.allclose(action, ensembled(t, coeff), rtol=0, atol=1e-3), t
    assert fake.calls == 3 * CHUNK  # a new chunk every step


def test_reset_clears_the_ensemble(meta, monkeypatch):
    coeff = 0.5
    policy, fake = _policy(meta, monkeypatch, temporal_ensemble_coeff=coeff, n_action_steps=1)
    policy.reset()
    for _ in range(3):
        policy.select_action({})
    policy.reset()  # a new episode: the chunks of the last one must not leak into it
    first = policy.select_action({})
    assert torch.equal(first, chunk_of_call(3)[:, 0])
    second = policy.select_action({})
    assert torch.allclose(second, ensembled(4, coeff, start=3), rtol=0, atol=1e-3)


def test_n_action_steps_plays_the_head_of_each_chunk(meta, monkeypatch):
    policy, fake = _policy(meta, monkeypatch, n_action_steps=3)
    policy.reset()
    for t in range(7):
        action = policy.select_action({})
        start = 3 * (t // 3)
        assert torch.equal(action, chunk_of_call(t // 3)[:, t - start]), t
    assert fake.calls == 3
    policy.reset()  # drops the queued rest of the chunk
    assert torch.equal(policy.select_action({}), chunk_of_call(3)[:, 0])


def test_ensembling_needs_one_action_step(meta):
    with pytest.raises(ValueError, match="n_action_steps=1"):
        ModAttnConfig(temporal_ensemble_coeff=0.01)  # n_action_steps defaults to the chunk (10)
    with pytest.raises(ValueError, match="n_action_steps"):
        ModAttnConfig(n_action_steps=0)
    cfg = ModAttnConfig(device="cpu", chunk_size=CHUNK, n_action_steps=CHUNK)
    cfg.temporal_ensemble_coeff = 0.01  # set on a loaded config (an evaluation): checked when the policy is built
    with pytest.raises(ValueError, match="n_action_steps=1"):
        make_policy(cfg, ds_meta=meta)


def test_execution_options_reach_a_saved_checkpoint(meta, tmp_path):
    """What `modattn-data eval --policy CKPT` reads (the saved config) and what `--policy.path=CKPT
    --policy.temporal_ensemble_coeff=... --policy.n_action_steps=1` of lerobot-eval / lerobot-train give."""
    make_policy(ModAttnConfig(device="cpu"), ds_meta=meta).save_pretrained(tmp_path / "plain")
    cfg = PreTrainedConfig.from_pretrained(
        tmp_path / "plain", cli_overrides=["--temporal_ensemble_coeff=0.01", "--n_action_steps=1"])
    assert cfg.temporal_ensemble_coeff == 0.01 and cfg.n_action_steps == 1
    policy = get_policy_class(cfg.type).from_pretrained(tmp_path / "plain", config=cfg)
    assert policy._ensembler is not None
    policy.save_pretrained(tmp_path / "ensembled")
    cfg = PreTrainedConfig.from_pretrained(tmp_path / "ensembled")
    assert cfg.temporal_ensemble_coeff == 0.01 and cfg.n_action_steps == 1
    assert get_policy_class(cfg.type).from_pretrained(tmp_path / "ensembled", config=cfg)._ensembler is not None
