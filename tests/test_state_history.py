"""ModAttn's proprioceptive history (`--policy.state_history`): the past states read from the dataset
in training are the ones the policy keeps itself at run time, frame for frame; the history encoder
starts at zero, so adding history to a checkpoint keeps its behaviour; bad offsets are refused."""

from __future__ import annotations

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors

from modattn_data.errors import ConfigError
from modattn_train.configuration_modattn import ModAttnConfig
from modattn_train.modeling_modattn import ModAttnPolicy
from modattn_train.state_history import StateBuffer
from modattn_train.synthetic import make_synthetic_dataset

REPO = "local/modattn_synthetic"
CHUNK = 4
OFFSETS = [1, 3, 6]


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn_hist") / "ds"
    make_synthetic_dataset(root, episodes=2, frames=9, image_size=32, state_dim=8, use_videos=False)
    return LeRobotDataset(REPO, root=root, delta_timestamps={"action": [i / 20 for i in range(CHUNK)]})


def _policy(ds, **kw):
    cfg = ModAttnConfig(device="cpu", chunk_size=CHUNK, n_action_steps=1, **kw)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    return policy, pre


class Spy:
    """Stands in for the network's forward: keeps the history argument of every call."""

    def __init__(self, net):
        self.net, self.histories = net, []

    def __call__(self, img, lang, state, history=None, **kwargs):
        self.histories.append(None if history is None else history.clone())
        return self.net.__class__.forward(self.net, img, lang, state, history, **kwargs)


def _frames(ds, episode):
    lo = int(ds.meta.episodes["dataset_from_index"][episode])
    hi = int(ds.meta.episodes["dataset_to_index"][episode])
    return [ds[i] for i in range(lo, hi)]


def _batched(item):
    return {k: (v.unsqueeze(0) if isinstance(v, torch.Tensor) else [v] if isinstance(v, str) else v)
            for k, v in item.items()}


def test_training_history_is_the_run_time_history(ds, monkeypatch):
    """Episode 1 (not the first: the dataset's global index is offset) played frame by frame through
    select_action gives, at every step, the history the training path reads for that frame."""
    policy, pre = _policy(ds, state_history=OFFSETS)
    spy = Spy(policy.net)
    monkeypatch.setattr(policy.net, "forward", spy)
    frames = _frames(ds, 1)
    assert len(frames) > max(OFFSETS), "the episode must be longer than the longest offset"
    trained = []
    for item in frames:  # training path: batches carry the frame's index
        batch = pre(_batched(item))
        policy._encode(batch)
        trained.append(spy.histories[-1])
    spy.histories.clear()
    policy.reset()
    for item in frames:  # run time: what an environment gives (no index, no frame_index)
        obs = {k: v for k, v in _batched(item).items() if k.startswith("observation.") or k == "task"}
        batch = pre(obs)
        assert "index" not in batch
        policy.select_action(batch)
    assert len(spy.histories) == len(frames)
    for t, (a, b) in enumerate(zip(trained, spy.histories, strict=True)):
        assert a.shape == (1, len(OFFSETS) * 8)
        assert torch.allclose(a, b, atol=1e-5), f"frame {t}: {a} vs {b}"
    # before the episode's first frame the history reads the first frame: zero differences at t = 0
    assert torch.count_nonzero(trained[0]) == 0
    # and it moves: the states differ across the episode
    assert torch.count_nonzero(trained[-1]) > 0
    # reset() starts the next episode afresh
    policy.reset()
    policy.select_action(pre({k: v for k, v in _batched(frames[-1]).items() if k.startswith("observation.") or k == "task"}))
    assert torch.count_nonzero(spy.histories[-1]) == 0


def test_history_starts_at_zero_so_a_checkpoint_keeps_its_behaviour(ds, tmp_path):
    plain, pre = _policy(ds)
    plain.save_pretrained(tmp_path / "plain")
    cfg = ModAttnConfig.from_pretrained(tmp_path / "plain")
    cfg.state_history = OFFSETS
    cfg.pretrained_path = str(tmp_path / "plain")
    with_history = make_policy(cfg, ds_meta=ds.meta)
    assert any(k.startswith("net.history.") for k in with_history.state_dict())
    batch = pre(_batched(_frames(ds, 0)[5]))
    plain.eval(), with_history.eval()
    assert torch.allclose(plain.predict_action_chunk(batch), with_history.predict_action_chunk(batch), atol=1e-6)
    # the history changes the proprioception token once its encoder has learned something
    torch.nn.init.normal_(with_history.net.history[-1].weight)
    assert not torch.allclose(plain.predict_action_chunk(batch), with_history.predict_action_chunk(batch), atol=1e-6)


def test_a_saved_history_policy_needs_a_dataset_for_dataset_frames(ds, tmp_path):
    policy, pre = _policy(ds, state_history=OFFSETS)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = ModAttnPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.state_history == OFFSETS
    batch = pre(_batched(_frames(ds, 0)[3]))
    with pytest.raises(ConfigError, match="attach_past_states"):
        loaded._encode(batch)
    loaded.attach_past_states(ds.root, ds.meta.stats)
    policy.eval(), loaded.eval()
    assert torch.allclose(policy.predict_action_chunk(batch), loaded.predict_action_chunk(batch), atol=1e-6)


@pytest.mark.parametrize("offsets", [[3, 1], [0, 2], [2, 2], [1, 500]])
def test_bad_offsets_are_refused(offsets):
    with pytest.raises(ValueError, match="state_history"):
        ModAttnConfig(state_history=offsets)


def test_state_buffer_answers_the_first_frame_before_the_episode():
    buf = StateBuffer([2, 4])
    for t in range(6):
        buf.push(torch.full((1, 3), float(t)))
        past = buf.past()
        assert past[0, 0, 0].item() == max(0, t - 2) and past[0, 1, 0].item() == max(0, t - 4)


def test_the_experiment_script_trains_with_and_without_history(tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from experiments.state_history import HistoryConfig, HistoryRun, paired, summarise

    run = HistoryRun(HistoryConfig(out=str(tmp_path / "run"), dry_run=True, offsets=[2, 4]))
    run.execute()
    train = [c for c in run.commands if "lerobot-train" in c]
    assert len(train) == 6
    assert [("--policy.state_history=[2,4]" in c) for c in train] == [False, True] * 3
    assert all("--policy.path=" in c for c in train[2:]) and not any("--policy.path=" in c for c in train[:2])
    # the mix variants train on the put-down demonstrations merged with the base policy's DAgger episodes
    assert all("mix_labeled" in c for c in train[4:]) and not any("mix_labeled" in c for c in train[:4])
    dagger = [c for c in run.commands if " record " in c and "--policy " in c]
    assert len(dagger) == 1 and "--task all" in dagger[0] and "--beta 0.3" in dagger[0]
    merge = [c for c in run.commands if "--operation.type=merge" in c]
    assert len(merge) == 1 and "panda_putdown," in merge[0] and "dagger_base]" in merge[0]
    errors = [c for c in run.commands if "modattn_data.eval.module_errors" in c]  # base and the 4 fine-tunes
    assert len(errors) == 5 and all("panda_heldout_labeled" in c for c in errors)
    evals = [c for c in run.commands if " eval --policy" in c]
    assert len(evals) == 11 and all("--task putdown" in c for c in evals[:7])
    assert all("--task" not in c and ("finetune" in c or "mix" in c) for c in evals[7:])
    only = HistoryRun(HistoryConfig(out=str(tmp_path / "run2"), dry_run=True, variants=["finetune_history"]))
    only.execute()
    assert not any("--operation.type=merge" in c or "--policy " in c and " record " in c for c in only.commands)
    with pytest.raises(ConfigError, match="variants"):
        HistoryRun(HistoryConfig(out=str(tmp_path / "x"), variants=["nope"]))

    end = {"height": 0.05, "moved": 0.0, "tilt": 0.0, "turn": 2.0, "grasped": True, "touched": True, "max_rise": 0.1}
    eps = [{"task": "putdown", "success": i < 3, "end_state": end} for i in range(5)]
    results = {"episodes": eps, "summary": {"tasks": {"putdown": {"failures": {"not_placed": 2}, "TAR3D_cm": 1.0}}}}
    g = summarise(results, 5)
    assert g["successes"] == 3 and g["failed_holding_at_cap"] == 2 and g["held_turn_deg"] == [114.6, 114.6]
    with pytest.raises(ConfigError, match="--eval-episodes"):
        summarise(results, 30)
    a = [{"seed": i, "success": i in (0, 1)} for i in range(4)]
    b = [{"seed": i, "success": i in (1, 2, 3)} for i in range(4)]
    assert paired(a, b) == {"only_first": 1, "only_second": 2, "both": 1, "neither": 0}
    with pytest.raises(ConfigError, match="other episodes"):
        paired(a, [{**e, "seed": 9} for e in b])


def test_ship_copies_the_fine_tune_with_a_readme_naming_its_commands_and_its_base(tmp_path):
    import json
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from experiments.state_history import SHIP_MARK, HistoryConfig, HistoryRun, names_path

    assert names_path("--policy.path=checkpoints/panda_small --x", "checkpoints/panda_small")
    assert names_path("--policy checkpoints/panda_small", "checkpoints/panda_small")
    assert not names_path("--policy checkpoints/panda_small_dagger8 --x", "checkpoints/panda_small")

    base = tmp_path / "base"
    base.mkdir()
    (base / "config.json").write_text("{}")
    (base / "model.safetensors").write_bytes(b"old")
    (base / "README.md").write_text("# panda_small: base\n\nTrained by the base recipe.\n")
    cfg = HistoryConfig(out=str(tmp_path / "run"), base=str(base), ship_to=str(base), variants=["mix_history"],
                        ship_variant="mix_history", step="ship")
    run = HistoryRun(cfg)
    with pytest.raises(ConfigError, match="nothing to ship"):
        run.execute()
    src = run.policy_dir("mix_history")
    src.mkdir(parents=True)
    (src / "config.json").write_text("{}")
    (src / "model.safetensors").write_bytes(b"new")
    summary = {"episodes": 90, "successes": 60, "success_rate": 60 / 90, "success_ci95": [0.56, 0.75],
               "tasks": {t: {"successes": 20, "episodes": 30} for t in ("pick", "push", "putdown")}}
    (run.eval_all_dir("mix_history")).mkdir(parents=True)
    (run.eval_all_dir("mix_history") / "results.json").write_text(json.dumps({"summary": summary}))
    with pytest.raises(ConfigError, match="--step confirm"):  # chosen on seed 0: played on other layouts first
        run.execute()
    run.confirm_dir("mix_history").mkdir(parents=True)
    (run.confirm_dir("mix_history") / "results.json").write_text(json.dumps({"summary": {**summary, "successes": 50}}))
    run.log.state["train_mix_history"] = {"command": "lerobot-train --policy.path=x", "commit": "abc1234"}
    run.log.state["merge"] = {"command": "lerobot-edit-dataset --operation.type=merge"}
    run.execute()
    assert (base / "model.safetensors").read_bytes() == b"new"
    readme = (base / "README.md").read_text()
    assert SHIP_MARK in readme and "lerobot-train --policy.path=x" in readme and "--operation.type=merge" in readme
    assert "60 (66.7%" in readme and "pick 20/30" in readme and "eval seed 1: 50 (" in readme
    assert "## The base checkpoint" in readme and "Trained by the base recipe." in readme
    assert "is the base: they ran before" not in readme  # base and ship_to are one folder here
    with pytest.raises(ConfigError, match="itself a checkpoint shipped"):  # one folder: the base is now the shipped one
        run.execute()
    # shipped next to the base it keeps: a second ship writes the README again; commands that named the
    # shipping folder (run while it held the base) are said to mean the base
    kept = tmp_path / "kept"
    kept.mkdir()
    for name in ("config.json", "model.safetensors"):
        (kept / name).write_bytes(b"old")
    (kept / "README.md").write_text("# panda_small: base\n\nTrained by the base recipe.\n")
    beside = HistoryRun(HistoryConfig(out=str(tmp_path / "run"), base=str(kept), ship_to=str(base),
                                      variants=["mix_history"], ship_variant="mix_history", step="ship"))
    beside.log.state["train_mix_history"] = {"command": f"lerobot-train --policy.path={base} --steps=2", "commit": "abc"}
    assert beside.execute() == [base / "README.md"]
    again = (base / "README.md").read_text()
    assert f"In these commands `{base}` is the base" in again and f"kept as `{kept}`" in again
    assert beside.execute() == [base / "README.md"] and (base / "README.md").read_text() == again
    with pytest.raises(ConfigError, match="--ship-variant"):
        HistoryRun(HistoryConfig(out=str(tmp_path / "x"), step="ship"))
    with pytest.raises(ConfigError, match="--confirm-seed"):
        HistoryRun(HistoryConfig(out=str(tmp_path / "x"), ship_variant="mix_history", confirm_seed=0))
    confirm = HistoryRun(HistoryConfig(out=str(tmp_path / "y"), base=str(base), dry_run=True, step="confirm",
                                       variants=["mix_history"], ship_variant="mix_history"))
    confirm.execute()
    assert len(confirm.commands) == 2 and all("--seed 1 " in c and "--task" not in c for c in confirm.commands)
