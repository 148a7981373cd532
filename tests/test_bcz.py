"""BC-Z baseline (`--policy.type=bcz`): shapes, action queue, FiLM conditioning, config errors,
LeRobot's factories, datasets without label.*, transfer to another joint count and
`reinit_modules`, and a real `lerobot-train` run whose checkpoint loads
with `modattn_data.eval.closed_loop.load_policy`, round-trips through save/from_pretrained and
rolls out in the simulated scene (`modattn-data eval`, `lerobot-eval`).

Tiny throughout: a synthetic 32 px dataset (modattn_train.synthetic), the `small` preset at 32 px.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import get_policy_class, make_policy, make_policy_config, make_pre_post_processors

from modattn_data.lerobot_compat import tracking_off
from modattn_train.configuration_bcz import PRESETS, BCZConfig
from modattn_train.modeling_bcz import BCZPolicy
from modattn_train.synthetic import make_synthetic_dataset

REPO = "local/modattn_synthetic"
CHUNK = 10
PX = 32


def _load(root, fps=20, repo=REPO):
    return LeRobotDataset(repo, root=root, video_backend="pyav",
                          delta_timestamps={"action": [i / fps for i in range(CHUNK)]})


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("bcz_syn") / "ds"
    make_synthetic_dataset(root, episodes=2, frames=6, image_size=PX, state_dim=8)
    return _load(root)


def _batch(ds, n=2):
    return next(iter(torch.utils.data.DataLoader(ds, batch_size=n, shuffle=False)))


def _policy(ds, **kw):
    cfg = BCZConfig(device="cpu", image_size=PX, **kw)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    return policy, pre, post


def test_forward_loss_and_action_queue(ds):
    policy, pre, post = _policy(ds, n_action_steps=3, augment_shift=0.1, augment_colour=0.2)
    assert not any(k.startswith("label.") for k in policy.config.input_features)
    batch = pre(_batch(ds, 2))
    assert any(k.startswith("label.") for k in _batch(ds, 2))  # the dataset has them; the policy ignores them
    policy.train()
    loss, metrics = policy.forward(batch)
    assert loss.dim() == 0 and torch.isfinite(loss) and metrics["l1"] == pytest.approx(loss.item())
    loss.backward()

    policy.eval()
    chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (2, CHUNK, 7)
    calls = []
    real = policy.predict_action_chunk
    policy.predict_action_chunk = lambda b: (calls.append(1), real(b))[1]
    policy.reset()
    played = [policy.select_action(batch) for _ in range(7)]
    assert all(a.shape == (2, 7) for a in played)
    assert len(calls) == 3  # steps 0, 3, 6: n_action_steps=3 actions per chunk
    for i in range(3):
        torch.testing.assert_close(played[i], chunk[:, i])
    assert post(played[0]).shape == (2, 7)


def _two_instructions(policy, batch):
    """The action chunks for the same image and state under two different instructions."""
    one = {k: (v[:1].repeat(2, *[1] * (v.dim() - 1)) if torch.is_tensor(v) else v) for k, v in batch.items()}
    one["task"] = ["pick up the red cube", "push the green bottle"]
    policy.eval()
    out = policy.predict_action_chunk(one)
    return out[0], out[1]


def test_film_conditions_on_the_instruction(ds):
    torch.manual_seed(0)
    policy, pre, _ = _policy(ds)
    batch = pre(_batch(ds, 2))
    a, b = _two_instructions(policy, batch)
    assert (a - b).abs().max() > 1e-4, "at init, two instructions give the same actions"

    opt = torch.optim.AdamW(policy.get_optim_params(), 1e-3)
    policy.train()
    for _ in range(3):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    a, b = _two_instructions(policy, batch)
    assert (a - b).abs().max() > 1e-4, "after training, two instructions give the same actions"

    films = policy.net.film_layers()
    assert len(films) == sum(policy.config.stage_blocks)  # one FiLM layer per residual block
    with torch.no_grad():
        for layer in films:
            layer.weight.zero_()
    a, b = _two_instructions(policy, batch)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)  # language enters only through FiLM


def test_lerobot_finds_the_policy_and_its_processors(ds, monkeypatch):
    import modattn_train.processor_bcz as proc

    assert get_policy_class("bcz") is BCZPolicy and BCZPolicy.name == "bcz"
    cfg = make_policy_config("bcz", device="cpu", image_size=PX)
    assert isinstance(cfg, BCZConfig) and cfg.type == "bcz"
    assert isinstance(make_policy(cfg, ds_meta=ds.meta), BCZPolicy)  # fills the config's features
    called = []
    real = proc.make_bcz_pre_post_processors
    monkeypatch.setattr(proc, "make_bcz_pre_post_processors", lambda c, **kw: (called.append(c), real(c, **kw))[1])
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    assert called == [cfg]
    # normalisation from the dataset's stats, not constants
    raw = _batch(ds, 2)
    out = pre(raw)
    st = ds.meta.stats["observation.state"]
    expect = (raw["observation.state"] - torch.as_tensor(st["mean"])) / (torch.as_tensor(st["std"]) + 1e-8)
    torch.testing.assert_close(out["observation.state"].float(), expect.float(), rtol=1e-4, atol=1e-4)


def test_trains_on_a_dataset_without_labels(ds, tmp_path):
    from lerobot.datasets.dataset_tools import remove_feature

    labels = [k for k in ds.meta.features if k.startswith("label.")]
    bare = remove_feature(ds, labels, output_dir=tmp_path / "bare", repo_id="local/bare")
    assert not any(k.startswith("label.") for k in bare.meta.features)
    policy, pre, _ = _policy(bare)
    policy.train()
    loss, _ = policy.forward(pre(_batch(_load(bare.root, repo="local/bare"), 2)))
    assert torch.isfinite(loss)


@pytest.mark.parametrize("kw,match", [
    ({"preset": "huge"}, r"unknown preset 'huge'; valid presets: paper, small"),
    ({"stage_channels": [16, 32]}, r"stage_channels, stage_blocks and stage_strides must .* same length"),
    ({"stage_blocks": [1, 0, 1]}, r"stage_blocks must be >= 1"),
    ({"image_size": 4}, r"image_size 4 is smaller than the encoder's total stride 16"),
    ({"n_action_steps": 11}, r"n_action_steps \(11\) must be between 1 and chunk_size \(10\)"),
    ({"temporal_ensemble_coeff": 0.01}, r"needs n_action_steps=1"),
    ({"text_encoder": "bert"}, r"unknown text_encoder 'bert'; valid: minilm, clip"),
    ({"text_encoder": "clip"}, r"text_encoder_path"),
    ({"scheduler": "step"}, r"unknown scheduler 'step'"),
    ({"augment_shift": 0.6}, r"augment_shift must be in \[0, 0.5\)"),
    ({"n_obs_steps": 2}, r"current observation only"),
    ({"reinit_modules": ["LANG"]}, r"reinit_modules: unknown module\(s\) \['LANG'\]; valid: \['HEAD', 'PROPRIO', 'VISION'\]"),
])
def test_bad_config_values(kw, match):
    with pytest.raises(ValueError, match=match):
        BCZConfig(**kw)


def test_presets_fill_unset_fields_and_the_command_line_wins():
    assert set(PRESETS) == {"small", "paper"}
    paper = BCZConfig(preset="paper")
    assert paper.image_size == 224 and paper.stage_channels == [64, 128, 256, 512] and paper.stage_blocks == [2] * 4
    small = BCZConfig(stage_channels=[8, 16, 16])
    assert small.image_size == 128 and small.stage_channels == [8, 16, 16]


# -- transfer: --policy.path onto another robot's dataset -----------------------------------------
@pytest.fixture(scope="module")
def ds7(tmp_path_factory):
    """Another robot: 6 joints + gripper (state 7; `ds` has 8)."""
    root = tmp_path_factory.mktemp("bcz_syn7") / "ds"
    make_synthetic_dataset(root, episodes=2, frames=6, image_size=PX, state_dim=7, seed=1)
    return _load(root)


def _from_checkpoint(path, ds, overrides=()):
    """What `lerobot-train --policy.path=<path> [--policy.X=...]` builds on `ds`."""
    cfg = BCZConfig.from_pretrained(path, cli_overrides=list(overrides))
    cfg.device = "cpu"
    cfg.pretrained_path = path
    return make_policy(cfg, ds_meta=ds.meta)


def test_transfer_recreates_the_state_encoder_for_another_joint_count(ds, ds7, tmp_path):
    source, _, _ = _policy(ds)
    source.save_pretrained(tmp_path / "a")
    moved = _from_checkpoint(tmp_path / "a", ds7)
    assert source.config.robot_state_feature.shape == (8,) and moved.config.robot_state_feature.shape == (7,)
    assert moved.config._transferred_from_state_dim == 8
    assert source.net.proprio[0].in_features == 8 and moved.net.proprio[0].in_features == 7
    sd_a, sd_b = source.state_dict(), moved.state_dict()
    assert sd_a.keys() == sd_b.keys()
    changed = {k for k in sd_a if sd_a[k].shape != sd_b[k].shape}
    assert changed == {"net.proprio.0.weight"}  # the state's first layer: the only new shape
    for k in sd_a:
        if k not in changed:
            assert torch.equal(sd_a[k], sd_b[k]), f"{k} was not loaded from the checkpoint"
    # trains and acts on the new robot's batches (normalised with its own stats)
    pre, post = make_pre_post_processors(moved.config, dataset_stats=ds7.meta.stats)
    batch = pre(_batch(ds7, 2))
    moved.train()
    loss, _ = moved.forward(batch)
    loss.backward()
    assert all(p.grad is not None for p in moved.get_optim_params())  # nothing is frozen
    assert post(moved.predict_action_chunk(batch)).shape == (2, CHUNK, 7)


def test_reinit_modules_with_the_same_joint_count_and_reload_as_trained(ds, tmp_path):
    source, _, _ = _policy(ds)
    source.save_pretrained(tmp_path / "a")
    moved = _from_checkpoint(tmp_path / "a", ds, ['--reinit_modules=["PROPRIO"]'])
    assert moved.config._transferred_from_state_dim is None
    sd_a, sd_b = source.state_dict(), moved.state_dict()
    for k in sd_a:
        if k.startswith("net.proprio."):
            assert sd_a[k].shape == sd_b[k].shape
            if k.endswith("weight"):
                assert not torch.equal(sd_a[k], sd_b[k]), f"{k} kept the checkpoint's values"
        else:
            assert torch.equal(sd_a[k], sd_b[k]), k
    # applied once: the fine-tuned checkpoint records no reinit_modules and reloads with what it learned
    assert moved.config.reinit_modules == []
    with torch.no_grad():
        for p in moved.net.proprio.parameters():
            p.add_(0.5)  # stands for the fine-tuning
    moved.save_pretrained(tmp_path / "b")
    assert json.loads((tmp_path / "b" / "config.json").read_text())["reinit_modules"] == []
    again = BCZPolicy.from_pretrained(tmp_path / "b")
    sd_b, sd_c = moved.state_dict(), again.state_dict()
    assert all(torch.equal(sd_b[k], sd_c[k]) for k in sd_b)


# -- lerobot-train through the installed entry point ---------------------------------------------
BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
       "TOKENIZERS_PARALLELISM": "false", "OMP_NUM_THREADS": "1"}


@pytest.mark.slow
def test_lerobot_train_then_load_round_trip_and_eval(tmp_path):
    from modattn_data.eval.closed_loop import load_policy

    data = tmp_path / "data"
    make_synthetic_dataset(data, episodes=1, frames=8, image_size=PX, state_dim=8)
    out = tmp_path / "train"
    exe = BIN / "lerobot-train"
    assert exe.exists(), f"{exe} missing: install lerobot (make setup)"
    cmd = [str(exe), "--policy.type=bcz", f"--policy.image_size={PX}", "--dataset.repo_id=" + REPO,
           f"--dataset.root={data}", "--dataset.video_backend=pyav", "--policy.device=cpu", tracking_off(),
           "--policy.push_to_hub=false", "--num_workers=0", "--log_freq=2", "--steps=4", "--batch_size=4",
           "--save_freq=4", f"--output_dir={out}", "--policy.optimizer_lr=1e-3"]
    proc = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=900)
    log = proc.stdout + proc.stderr
    (tmp_path / "train.log").write_text(log)
    assert proc.returncode == 0, log[-3000:]
    losses = [float(x) for x in re.findall(r"step:\d+ smpl:\S+ ep:\S+ epch:\S+ loss:([0-9.]+)", log)]
    assert len(losses) == 2 and all(x == x for x in losses), log[-2000:]
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").exists() and (ckpt / "policy_preprocessor.json").exists()

    policy, pre, post = load_policy(str(ckpt), "cpu", overrides={"n_action_steps": 2})
    assert isinstance(policy, BCZPolicy) and policy.config.image_size == PX
    raw = _batch(_load(data), 2)
    obs = {k: v for k, v in raw.items() if k.startswith("observation.") or k == "task"}
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (2, 7) and torch.isfinite(action).all()

    policy.save_pretrained(tmp_path / "again")
    again = BCZPolicy.from_pretrained(tmp_path / "again")
    sd_a, sd_b = policy.state_dict(), again.state_dict()
    assert sd_a.keys() == sd_b.keys() and all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    batch = pre(obs)
    assert torch.equal(policy.predict_action_chunk(batch), again.predict_action_chunk(batch))

    # closed loop in the simulated scene: modattn-data eval and LeRobot's lerobot-eval
    from modattn_data.cli import main as modattn_data

    ev = tmp_path / "ev"
    assert modattn_data(["eval", "--policy", str(ckpt), "--robot", "panda", "--episodes", "1", "--max-steps", "4",
                         "--out", str(ev), "--quiet"]) == 0
    res = json.loads((ev / "results.json").read_text())
    assert len(res["episodes"]) == 1 and res["episodes"][0]["steps"] == 4
    le = tmp_path / "le"
    proc = subprocess.run(
        [str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=modattn", "--env.task=pick",
         f"--env.camera_size={PX}", "--env.episode_length=4", "--eval.n_episodes=1", "--eval.batch_size=1",
         "--policy.device=cpu", f"--output_dir={le}"],
        env=ENV, capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    assert json.loads((le / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
