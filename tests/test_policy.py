"""ModAttn policy: shapes per preset, supervised-attention loss, curriculum, ablations, save/load, transfer.

All on a tiny synthetic labelled dataset (modattn_train.synthetic) built once per module.
"""

from __future__ import annotations

import json
import math

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors

from modattn_train.configuration_modattn import ModAttnConfig
from modattn_train.curriculum import Curriculum
from modattn_train.losses import (
    attention_on,
    pair_heads,
    supervised_attention_loss,
    uv_to_patch,
)
from modattn_train.modeling_modattn import ModAttnPolicy
from modattn_train.synthetic import make_synthetic_dataset

REPO = "local/modattn_synthetic"
CHUNK = 10


def _load(root, fps=20):
    return LeRobotDataset(REPO, root=root, video_backend="pyav",
                          delta_timestamps={"action": [i / fps for i in range(CHUNK)]})


@pytest.fixture(scope="module")
def ds7(tmp_path_factory):
    """7 joints + gripper (state 8)."""
    root = tmp_path_factory.mktemp("syn7") / "ds"
    make_synthetic_dataset(root, episodes=3, frames=8, image_size=64, state_dim=8)
    return _load(root)


@pytest.fixture(scope="module")
def ds6(tmp_path_factory):
    """6 joints + gripper (state 7): another robot."""
    root = tmp_path_factory.mktemp("syn6") / "ds"
    make_synthetic_dataset(root, episodes=2, frames=8, image_size=64, state_dim=7, seed=1)
    return _load(root)


def _batch(ds, n=4):
    dl = torch.utils.data.DataLoader(ds, batch_size=n, shuffle=False)
    return next(iter(dl))


def _policy(ds, **kw):
    cfg = ModAttnConfig(device="cpu", **kw)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    return policy, pre, post


@pytest.mark.parametrize("preset,grid", [("small", 16), ("paper", 28)])
def test_shapes_for_every_preset(ds7, preset, grid):
    policy, pre, post = _policy(ds7, preset=preset)
    cfg = policy.config
    assert cfg.grid_size == grid
    batch = pre(_batch(ds7, 2))
    out = policy._encode(batch)
    n_tokens = grid * grid + 2 + len(policy.spec.module_names)
    for m in policy.spec.module_names:
        assert out["attn"][m].shape == (2, cfg.n_heads, n_tokens)
        assert torch.allclose(out["attn"][m].sum(-1), torch.ones(2, cfg.n_heads), atol=1e-5)
    assert out["outputs"]["CTRL"].shape == (2, CHUNK * 7)
    assert out["outputs"]["TAR3D"].shape == (2, 3)
    assert out["outputs"]["TAR2D"].shape == (2, 2)
    assert out["outputs"]["LANG"].shape == (2, len(cfg.target_names))
    chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (2, CHUNK, 7)
    assert post(chunk).shape == (2, CHUNK, 7)
    mods = policy.last_module_outputs
    assert mods["TAR2D"]["attention_image"].shape == (2, grid, grid)
    assert mods["TAR3D"]["value"].shape == (2, 3)
    assert len(mods["LANG"]["names"]) == 2


@pytest.mark.parametrize("encoding", ["fourier", "learned"])
def test_position_encodings(ds7, encoding):
    policy, pre, _ = _policy(ds7, position_encoding=encoding)
    out = policy._encode(pre(_batch(ds7, 2)))
    assert out["outputs"]["TAR3D"].shape == (2, 3)
    if encoding == "fourier":
        from modattn_train.network import fourier_grid

        f = fourier_grid(4, 2)
        assert f.shape == (16, 2 + 4 * 2)
        # row-major patch centres: token 1 is row 0 / column 1, token 4 is row 1 / column 0
        assert torch.allclose(f[1, :2], torch.tensor([-0.25, -0.75]))
        assert torch.allclose(f[4, :2], torch.tensor([-0.75, -0.25]))
    with pytest.raises(ValueError, match="position_encoding"):
        ModAttnConfig(position_encoding="sinusoid")


def test_cosine_schedule_spans_the_run():
    assert ModAttnConfig(device="cpu").get_scheduler_preset() is None  # the paper's constant rate
    cfg = ModAttnConfig(device="cpu", scheduler="cosine", optimizer_lr=1e-3, scheduler_final_lr_ratio=0.1)
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=cfg.optimizer_lr)
    sched = cfg.get_scheduler_preset().build(opt, num_training_steps=40)
    lrs = []
    for _ in range(41):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(1e-3) and lrs[40] == pytest.approx(1e-4)
    assert lrs[20] == pytest.approx(5.5e-4, rel=1e-3) and all(a >= b for a, b in zip(lrs, lrs[1:]))


def test_supervised_attention_loss_hand_computed():
    # one query, 2x2 image grid + 1 extra token; 2 heads; frames: patch (row 1, col 0) and the extra token
    attn = torch.tensor([
        [[0.1, 0.2, 0.3, 0.3, 0.1], [0.3, 0.2, 0.1, 0.1, 0.3]],  # head mean: .2 .2 .2 .2 .2
        [[0.0, 0.0, 0.5, 0.0, 0.5], [0.0, 0.0, 0.9, 0.0, 0.1]],  # head mean: 0 0 .7 0 .3
    ])
    key, inside = uv_to_patch(torch.tensor([[0.25, 0.75], [0.9, 0.1]]), 2, 2)
    assert key.tolist() == [2, 1] and inside.all()
    mass = attention_on(attn, torch.tensor([2, 4]))
    assert torch.allclose(mass, torch.tensor([0.2, 0.3]))
    loss = supervised_attention_loss(mass, kind="mse")
    assert math.isclose(loss.item(), ((0.2 - 1) ** 2 + (0.3 - 1) ** 2) / 2, rel_tol=1e-6)
    ce = supervised_attention_loss(mass, kind="ce")
    assert math.isclose(ce.item(), -(math.log(0.2) + math.log(0.3)) / 2, rel_tol=1e-6)
    masked = supervised_attention_loss(mass, torch.tensor([True, False]))
    assert math.isclose(masked.item(), (0.2 - 1) ** 2, rel_tol=1e-6)
    # neighbourhood: radius 1 around patch 2 on a 2x2 grid covers all 4 patches
    near = attention_on(attn, torch.tensor([2, 2]), image_grid=(2, 2), neighbors=1)
    assert torch.allclose(near, torch.tensor([0.8, 0.7]))
    # heads per pair: split deals heads round-robin, mean shares all of them
    assert pair_heads(2, 4) == [[0, 2], [1, 3]]
    assert pair_heads(3, 2) == [[0], [1], [0]]
    assert pair_heads(2, 4, "mean") == [[0, 1, 2, 3], [0, 1, 2, 3]]
    first_head = attention_on(attn[:, [0]], torch.tensor([2, 4]))
    assert torch.allclose(first_head, torch.tensor([0.3, 0.5]))


def test_curriculum_advances_on_plateau_and_never_before():
    cur = Curriculum(["A", "B", "C"], patience=2, min_delta=0.01, min_steps=3, max_steps=1000, min_delta_abs=1e-3)
    assert cur.active() == ["A"]
    for loss in [1.0, 0.8, 0.6, 0.5, 0.4, 0.3]:  # steady progress: no advance
        cur.step()
        assert not cur.observe(loss)
    assert cur.index == 0
    assert not cur.observe(0.299)  # < 1% better: first bad round
    assert cur.index == 0
    assert cur.observe(0.2995)  # second bad round = plateau
    assert cur.active() == ["A", "B"] and int(cur.steps_in_stage) == 0
    # min_steps: a plateau right after a stage starts does not count
    cur.observe(0.5)
    cur.observe(0.5)
    assert not cur.observe(0.5) and cur.index == 1
    for _ in range(3):
        cur.step()
    assert cur.observe(0.5) and cur.index == 2
    assert cur.is_last and not cur.observe(0.5) and not cur.step()  # CTRL (last) never ends
    budget = Curriculum(["A", "B"], max_steps=5)
    for i in range(5):
        advanced = budget.step()
        assert advanced == (i == 4)
    assert budget.index == 1
    # a loss creeping towards 0 (each round 10% better, but by less than min_delta_abs) is a plateau
    tiny = Curriculum(["A", "B"], patience=2, min_delta=0.01, min_delta_abs=1e-3)
    assert not tiny.observe(1e-3)
    assert not tiny.observe(9e-4)
    assert tiny.observe(8.1e-4)
    off = Curriculum(["A", "B", "C"], enabled=False)
    assert off.active() == ["A", "B", "C"]


def test_policy_curriculum_and_ablations(ds7):
    policy, pre, _ = _policy(ds7, curriculum_window=1, curriculum_patience=1, curriculum_min_steps=0)
    batch = pre(_batch(ds7, 4))
    assert policy.curriculum.stages == policy.spec.curriculum()
    assert policy.curriculum.stages[-1] == "CTRL"
    loss, info = policy.forward(batch)
    assert math.isclose(loss.item(), info["loss_LANG"], rel_tol=1e-5)  # stage 0: LANG only
    policy.update()  # first round sets the best value
    policy.forward(batch)
    policy.update()  # same batch, no training: plateau -> stage 1
    assert policy.curriculum.index == 1
    loss, info = policy.forward(batch)
    first_two = info[f"loss_{policy.curriculum.stages[0]}"] + info[f"loss_{policy.curriculum.stages[1]}"]
    assert math.isclose(loss.item(), first_two, rel_tol=1e-5)

    # a held-out eval pass (lerobot-train: policy.eval(); forward(...); policy.train()) is one validation round
    val, _, _ = _policy(ds7, curriculum_patience=1, curriculum_min_steps=0, curriculum_window=10_000)
    for _ in range(2):
        val.eval()
        with torch.no_grad():
            val.forward(batch)
            val.forward(batch)
        assert val.curriculum.index == 0
        val.train()
    assert val.curriculum.index == 1 and val._seen_validation

    flat, _, _ = _policy(ds7, hierarchical=False)
    loss, info = flat.forward(batch)
    assert math.isclose(loss.item(), sum(info[f"loss_{m}"] for m in flat.spec.module_names), rel_tol=1e-5)

    noattn, _, _ = _policy(ds7, supervised_attention=False, hierarchical=False)
    noattn.load_state_dict(flat.state_dict())
    loss_na, _ = noattn.forward(batch)
    assert loss_na.item() < loss.item()  # the attention terms are gone
    with torch.no_grad():
        out = noattn._encode(batch)
        losses, _ = noattn.compute_losses(batch, out)
    # without supervised attention LANG's loss is its cross-entropy only
    logits = out["outputs"]["LANG"]
    tgt = torch.as_tensor(ds7.hf_dataset["label.target_index"][:4]).reshape(-1)
    assert math.isclose(losses["LANG"].item(), torch.nn.functional.cross_entropy(logits, tgt).item(), rel_tol=1e-5)


def test_label_errors_are_in_metres(ds7):
    policy, pre, _ = _policy(ds7)
    batch = pre(_batch(ds7, 4))
    with torch.no_grad():
        out = policy._encode(batch)
        _, info = policy.compute_losses(batch, out)
        pred_m = policy.label_norm.unnormalize("label.target_pos", out["outputs"]["TAR3D"])
    truth = torch.stack([torch.as_tensor(x) for x in ds7.hf_dataset["label.target_pos"][:4]])
    assert math.isclose(info["TAR3D_err_m"], (pred_m - truth).norm(dim=-1).mean().item(), rel_tol=1e-4)
    stats = ds7.meta.stats["label.target_pos"]
    assert torch.allclose(policy.label_norm.mean__label__target_pos, torch.as_tensor(stats["mean"]).float())


def test_free_form_instructions(ds7):
    policy, pre, post = _policy(ds7)
    obs = {k: v[:1] for k, v in _batch(ds7, 1).items() if k.startswith("observation.")}
    for text in ["pikc up teh grene botle!!", "could you maybe grab that blue thing", "cube. red. now"]:
        policy.reset()
        action = post(policy.select_action(pre({**obs, "task": [text]})))
        assert action.shape == (1, 7) and torch.isfinite(action).all()
        assert policy.last_module_outputs["LANG"]["names"][0] in policy.config.target_names


def test_save_load_round_trip(ds7, tmp_path):
    policy, pre, post = _policy(ds7, freeze_modules=["LANG"])
    opt = torch.optim.AdamW(policy.get_optim_params(), 1e-3)
    batch = pre(_batch(ds7, 4))
    policy.train()
    loss, _ = policy.forward(batch)
    loss.backward()
    opt.step()
    policy.curriculum.stage.fill_(2)
    policy.save_pretrained(tmp_path / "ckpt")
    pre.save_pretrained(tmp_path / "ckpt")
    saved = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert saved["type"] == "modattn" and saved["hierarchy_json"] and saved["label_dims"]
    loaded = ModAttnPolicy.from_pretrained(tmp_path / "ckpt")  # no dataset: the checkpoint is self-contained
    assert loaded.config.hierarchy_json == policy.config.hierarchy_json
    assert loaded.config.target_names == policy.config.target_names
    sd_a, sd_b = policy.state_dict(), loaded.state_dict()
    assert sd_a.keys() == sd_b.keys()
    for k in sd_a:
        assert torch.equal(sd_a[k], sd_b[k]), k
    assert loaded.curriculum.index == 2
    policy.eval()
    assert torch.equal(policy.predict_action_chunk(batch), loaded.predict_action_chunk(batch))
    assert not any(p.requires_grad for n, p in loaded.named_parameters() if n.startswith("net.blocks.LANG."))


def test_transfer_7_to_6_joints(ds7, ds6, tmp_path):
    policy, _, _ = _policy(ds7)
    policy.save_pretrained(tmp_path / "a")
    cfg = ModAttnConfig.from_pretrained(tmp_path / "a", cli_overrides=['--freeze_modules=["LANG","TAR2D","TAR3D"]'])
    cfg.device = "cpu"
    cfg.pretrained_path = tmp_path / "a"
    moved = make_policy(cfg, ds_meta=ds6.meta)  # what lerobot-train --policy.path=<a> does with robot B's data
    assert moved.config.robot_state_feature.shape == (7,)
    assert moved.net.proprio[0].in_features == 7
    sd_a, sd_b = policy.state_dict(), moved.state_dict()
    for k in sd_a:
        if k.startswith("net.proprio."):
            continue
        assert torch.equal(sd_a[k], sd_b[k]), k  # everything but PROPRIO is kept
    assert moved.curriculum.stages[0] == "EE2D"  # frozen LANG is not trained again
    frozen = {n for n, p in moved.named_parameters() if not p.requires_grad}
    assert any(n.startswith("net.blocks.TAR3D.") for n in frozen)
    assert not any(n.startswith("net.blocks.EE3D.") for n in frozen)
    pre, post = make_pre_post_processors(moved.config, dataset_stats=ds6.meta.stats)
    batch = pre(_batch(ds6, 2))
    moved.train()
    loss, _ = moved.forward(batch)
    loss.backward()
    assert post(moved.predict_action_chunk(batch)).shape == (2, CHUNK, 7)


def test_render_episode_with_module_outputs(ds7, tmp_path):
    from modattn_data.cli import main as modattn_data

    policy, pre, post = _policy(ds7)
    ckpt = tmp_path / "ckpt"
    policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    out, jl = tmp_path / "ep.mp4", tmp_path / "ep.jsonl"
    assert modattn_data(["render", "--policy", str(ckpt), "--root", str(ds7.root), "--repo-id", REPO,
                         "--episode", "1", "--out", str(out), "--jsonl", str(jl), "--size", "128"]) == 0
    import cv2

    cap = cv2.VideoCapture(str(out))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 8
    ok, frame = cap.read()
    assert ok and frame.shape == (128, 128, 3)
    rows = [json.loads(line) for line in jl.read_text().splitlines()]
    assert len(rows) == 8 and rows[0]["LANG"]["object"] in policy.config.target_names
    assert len(rows[0]["TAR3D"]["value"]) == 3 and len(rows[0]["TAR2D"]["attention_peak_patch"]) == 2
    assert modattn_data(["render", "--policy", str(tmp_path / "nope"), "--root", str(ds7.root),
                         "--out", str(out)]) == 2


def test_clip_text_encoder_from_a_local_folder(ds7, tmp_path):
    """The CLIP option loads from a local folder (never a hub). No CLIP weights ship here, so the
    folder holds a small randomly initialised CLIP text model with a saved tokenizer: the loading,
    pooling and projection code path is the one real CLIP weights take."""
    from transformers import AutoTokenizer, CLIPTextConfig, CLIPTextModelWithProjection

    from modattn_train.text_encoder import SentenceEncoder, minilm_path

    folder = tmp_path / "clip"
    tok = AutoTokenizer.from_pretrained(minilm_path(), local_files_only=True)
    cfg = CLIPTextConfig(vocab_size=tok.vocab_size, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, projection_dim=24, max_position_embeddings=77,
                         eos_token_id=tok.sep_token_id, pad_token_id=tok.pad_token_id)
    CLIPTextModelWithProjection(cfg).save_pretrained(folder)
    tok.save_pretrained(folder)
    enc = SentenceEncoder("clip", str(folder))
    emb = enc(["pick up the red cube", "pcik teh red cueb!!"])
    assert emb.shape == (2, 24) and not torch.allclose(emb[0], emb[1])
    policy, pre, _ = _policy(ds7, text_encoder="clip", text_encoder_path=str(folder))
    out = policy._encode(pre(_batch(ds7, 2)))
    assert out["outputs"]["LANG"].shape[0] == 2
    with pytest.raises(FileNotFoundError, match="text_encoder_path"):
        SentenceEncoder("clip", str(tmp_path / "missing"))


# ---------------------------------------------------------------------------------------------
# LeRobot's own conventions for a policy (as lerobot's tests/policies/test_policies.py checks them)
# ---------------------------------------------------------------------------------------------
def _features_of(ds):
    """Policy features as LeRobot's dataset_to_policy_features makes them (camera CHW, state, action)."""
    from lerobot.configs import FeatureType, PolicyFeature

    cam = ds.meta.features["observation.images.workspace"]["shape"]
    return (
        {"observation.images.workspace": PolicyFeature(type=FeatureType.VISUAL, shape=(cam[2], cam[0], cam[1])),
         "observation.state": PolicyFeature(type=FeatureType.STATE, shape=tuple(ds.meta.features["observation.state"]["shape"]))},
        {"action": PolicyFeature(type=FeatureType.ACTION, shape=tuple(ds.meta.features["action"]["shape"]))},
    )


def test_policy_and_config_classes_follow_lerobot():
    import inspect

    from lerobot.policies.factory import get_policy_class, make_policy_config

    policy_cls = get_policy_class("modattn")
    cfg = make_policy_config("modattn")
    assert policy_cls is ModAttnPolicy and policy_cls.name == "modattn"
    assert issubclass(cfg.__class__, inspect.signature(policy_cls.__init__).parameters["config"].annotation)


def test_defaults_build_the_papers_hierarchy_and_round_trip(ds7, tmp_path):
    """make_policy_config defaults + a dataset's features, no dataset at all: the paper's hierarchy,
    the contract's label sizes; save_pretrained / from_pretrained give the same parameters."""
    from lerobot.policies.factory import make_policy_config

    from modattn_data.contract import OBJECT_NAMES
    from modattn_data.hierarchy import default_hierarchy

    cfg = make_policy_config("modattn", device="cpu")
    cfg.input_features, cfg.output_features = _features_of(ds7)
    policy = ModAttnPolicy(cfg)
    assert policy.spec.to_dict() == default_hierarchy().to_dict()
    assert policy.config.label_dims == {"label.ee_uv": 2, "label.target_uv": 2, "label.ee_pos": 3,
                                        "label.target_pos": 3, "label.displacement": 3}
    assert policy.config.class_targets == ["label.target_index"]
    assert policy.config.target_names == list(OBJECT_NAMES)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = ModAttnPolicy.from_pretrained(tmp_path / "ckpt", config=cfg)
    torch.testing.assert_close(list(policy.parameters()), list(loaded.parameters()), rtol=0, atol=0)
    again = ModAttnPolicy.from_pretrained(tmp_path / "ckpt")  # the config from the checkpoint alone
    assert again.spec.to_dict() == policy.spec.to_dict()
    # without labels in the batch nor a dataset, training says what is missing and how to add it
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds7.meta.stats)
    batch = pre({k: v for k, v in _batch(ds7, 2).items() if not k.startswith("label.")})
    with pytest.raises(ValueError, match=r"training needs the labels \[.*label\.target_index.*modattn-data label"):
        policy.forward(batch)
    policy.eval()
    assert policy.predict_action_chunk(batch).shape == (2, CHUNK, 7)  # inference needs no label


def test_unlabelled_dataset_builds_and_training_names_the_missing_labels(tmp_path):
    """A dataset without label.* (and no hierarchy spec) builds the policy from defaults through
    LeRobot's make_policy; only the training loss fails, naming the labels and `modattn-data label`."""
    from lerobot.datasets.dataset_tools import remove_feature
    from lerobot.policies.factory import make_policy_config

    make_synthetic_dataset(tmp_path / "src", episodes=1, frames=6, image_size=32)
    src = LeRobotDataset(REPO, root=tmp_path / "src", video_backend="pyav")
    labels = [k for k in src.meta.features if k.startswith("label.")]
    bare = remove_feature(src, labels, output_dir=tmp_path / "bare", repo_id="local/bare")
    assert not any(k.startswith("label.") for k in bare.meta.features)
    cfg = make_policy_config("modattn", device="cpu")
    policy = make_policy(cfg, ds_meta=bare.meta)
    assert policy.spec.curriculum()[-1] == "CTRL"
    ds = _load(bare.root)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=bare.meta.stats)
    with pytest.raises(ValueError, match=rf"training needs the labels .* the dataset at {bare.root} lacks them: "
                                         rf"`modattn-data label --root {bare.root}` adds them"):
        policy.forward(pre(_batch(ds, 2)))


def test_unknown_target_index_is_not_trained(ds7):
    """label.target_index = -1 (no target known, e.g. real data without sim.target_index): LANG's
    cross-entropy skips the frame instead of training class 0."""
    policy, pre, _ = _policy(ds7, hierarchical=False, supervised_attention=False)
    raw = _batch(ds7, 4)
    batch = pre(raw)
    batch.update({k: v for k, v in raw.items() if k.startswith("label.")})
    with torch.no_grad():
        out = policy._encode(batch)
        full, _ = policy.compute_losses(batch, out)
        unknown = dict(batch)
        unknown["label.target_index"] = torch.full_like(batch["label.target_index"], -1)
        none, _ = policy.compute_losses(unknown, out)
    assert full["LANG"].item() > 0 and none["LANG"].item() == 0.0


def test_the_datasets_hierarchy_spec_is_used(tmp_path):
    """A spec stored by `modattn-data label --hierarchy` (label.valid's feature info) wins over the default."""
    from modattn_data.hierarchy import HierarchySpec, ModuleSpec

    spec = HierarchySpec([
        ModuleSpec("LANG", ["language"], target="label.target_index"),
        ModuleSpec("TAR2D", ["LANG", "image:target"], target="label.target_uv"),
        ModuleSpec("TAR3D", ["TAR2D"], target="label.target_pos"),
        ModuleSpec("CTRL", ["LANG", "TAR3D", "proprio"], target="action"),
    ])
    make_synthetic_dataset(tmp_path / "ds", episodes=1, frames=6, image_size=32, spec=spec)
    ds = _load(tmp_path / "ds")
    policy, pre, _ = _policy(ds)
    assert policy.spec.to_dict() == spec.to_dict()
    assert policy.config.label_dims == {"label.target_uv": 2, "label.target_pos": 3}
    loss, _ = policy.forward(pre(_batch(ds, 2)))
    assert torch.isfinite(loss)


def test_the_plugin_imports_without_robosuite_or_pinocchio():
    """modattn_train runs on real robots: it must import with robosuite, Pinocchio and MuJoCo absent."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('robosuite', 'pinocchio', 'mujoco'):\n"
        "            raise ImportError('blocked ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "import modattn_train.modeling_modattn, modattn_train.processor_modattn, modattn_train.synthetic\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_object_names_come_from_the_recording(ds7):
    """LANG's classes are named after the recording's objects (the synthetic scene draws three)."""
    from modattn_train.synthetic import NAMES

    policy, _, _ = _policy(ds7)
    assert policy.config.target_names == list(NAMES)


def test_name_augmentation_swaps_training_sentences_only(ds7, tmp_path):
    """--policy.augment_names_file: in training the sentence encoder receives the sentences with their
    object renamed; at inference the recorded ones; the checkpoint carries the names."""
    names = tmp_path / "names.tsv"
    names.write_text("# synthetic objects\ncube\tred cube\ncube\tcrimson toy\npepsi\tblue pepsi\npepsi\tnavy can\n"
                     "bottle\tgreen bottle\nbottle\tolive vessel\n")
    policy, pre, _ = _policy(ds7, augment_names_file=str(names), augment_names_prob=1.0)
    encoder, seen = policy._text(), []
    encode = encoder.forward
    encoder.forward = lambda sentences: (seen.append(list(sentences)), encode(sentences))[1]
    batch = pre(_batch(ds7, 24))
    recorded = list(batch["task"])
    renamed = {"red cube": "crimson toy", "blue pepsi": "navy can", "green bottle": "olive vessel"}
    expected = []
    for s in recorded:
        old = next(n for n in renamed if n in s)
        expected.append(s.replace(old, renamed[old]))
    policy.train()
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss) and seen[-1] == expected and len(set(recorded)) == 3
    policy.eval()
    policy.predict_action_chunk(batch)
    assert seen[-1] == recorded
    policy.save_pretrained(tmp_path / "ckpt")
    names.unlink()  # the checkpoint is self-contained
    loaded = ModAttnPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.augment_names == {"cube": ["red cube", "crimson toy"], "pepsi": ["blue pepsi", "navy can"],
                                           "bottle": ["green bottle", "olive vessel"]}
    assert loaded._name_swap is not None and loaded._name_swap.prob == 1.0
    assert _policy(ds7, augment_names=loaded.config.augment_names, augment_names_prob=0.0)[0]._name_swap is None
    other = tmp_path / "other.tsv"
    other.write_text("cube\tred cube\ncube\truby toy\n")
    assert ModAttnConfig(augment_names=loaded.config.augment_names, augment_names_file=str(other)).augment_names == {
        "cube": ["red cube", "ruby toy"]}  # a file given again (a fine-tune's option) wins over saved names
    with pytest.raises(ValueError, match="no such file"):
        ModAttnConfig(device="cpu", augment_names_file=str(names))


def test_class_readers_see_only_the_decoded_class(ds7, tmp_path, caplog):
    """--policy.class_readers: the named modules read LANG's class embedding, not its slot; the
    embedding's columns start as the first training frames' class means; a checkpoint without it
    fine-tunes with it."""
    plain, pre, _ = _policy(ds7)
    plain.save_pretrained(tmp_path / "plain")
    cfg = ModAttnConfig.from_pretrained(tmp_path / "plain", cli_overrides=['--class_readers=["TAR2D","TAR3D"]',
                                                                             '--freeze_modules=["LANG"]'])
    cfg.device, cfg.pretrained_path = "cpu", tmp_path / "plain"
    with caplog.at_level("WARNING"):
        policy = make_policy(cfg, ds_meta=ds7.meta)  # lerobot-train --policy.path=plain --policy.class_readers=[...]
    assert "missing" not in caplog.text
    sd_plain = plain.state_dict()
    for k, v in policy.state_dict().items():
        assert k.startswith("net.class_embed.") or torch.equal(v, sd_plain[k]), k
    embed = policy.net.class_embed["LANG"]
    assert not embed.ready.any() and not embed.weight.requires_grad  # frozen with LANG
    batch = pre(_batch(ds7, 24))
    labels = policy._labels(batch, "cpu")["label.target_index"].reshape(-1)
    written = []
    hook = policy.net.blocks["LANG"].register_forward_hook(lambda mod, args, out: written.append(out[0].detach()))
    policy.train()
    loss, _ = policy.forward(batch)
    hook.remove()
    assert torch.isfinite(loss)
    assert embed.ready.nonzero().flatten().tolist() == sorted(set(labels.tolist()))
    for k in set(labels.tolist()):  # each column: the class's mean LANG slot in that first batch
        assert torch.allclose(embed.weight[:, k], written[0][labels == k].mean(0), atol=1e-6)
    policy.eval()
    with torch.no_grad():
        out = policy._encode(batch)
    assert torch.allclose(out["classes"]["LANG"], embed(out["outputs"]["LANG"]))  # what the readers read
    # with LANG's logits fixed, LANG's own slot no longer reaches the readers (nor the modules before
    # them), but still reaches the modules that read it as a slot
    with torch.no_grad():
        policy.net.decoders["LANG"][-1].weight.zero_()
        before = policy._encode(batch)["outputs"]
        policy.net.slots["LANG"].add_(1.0)
        after = policy._encode(batch)["outputs"]
    for m in ("EE2D", "TAR2D", "EE3D", "TAR3D"):
        assert torch.allclose(before[m], after[m], atol=1e-6), m
    assert not torch.allclose(before["CTRL"], after["CTRL"], atol=1e-4)
    # the checkpoint keeps the embedding and which columns are set
    policy.save_pretrained(tmp_path / "class")
    loaded = ModAttnPolicy.from_pretrained(tmp_path / "class")
    assert loaded.config.class_readers == ["TAR2D", "TAR3D"]
    assert torch.equal(loaded.net.class_embed["LANG"].ready, embed.ready)
    assert torch.equal(loaded.net.class_embed["LANG"].weight, embed.weight)
    no_classifier = {"modules": [
        {"name": "EE2D", "inputs": ["image:ee", "proprio"], "target": "label.ee_uv"},
        {"name": "EE3D", "inputs": ["EE2D"], "target": "label.ee_pos"},
        {"name": "CTRL", "inputs": ["EE3D", "language"], "target": "action"}]}
    with pytest.raises(ValueError, match="none in this hierarchy"):
        _policy(ds7, class_readers=["EE3D"], hierarchy_json=json.dumps(no_classifier))
    with pytest.raises(ValueError, match=r"\['LANG'\] come after no classifier.*'TAR2D'"):
        _policy(ds7, class_readers=["LANG"])


@pytest.mark.parametrize("see_language", [True, False])
def test_class_readers_see_language(ds7, see_language):
    """--policy.class_readers_see_language=false: the readers' attention on the sentence's token and on
    the slots they do not read is 0, so with LANG's class fixed another sentence embedding leaves them
    unchanged; with true it reaches them."""
    policy, pre, _ = _policy(ds7, class_readers=["TAR2D", "TAR3D"], class_readers_see_language=see_language)
    policy.eval()
    img, lang, state = policy._inputs(pre(_batch(ds7, 4)))
    net = policy.net
    with torch.no_grad():
        net.decoders["LANG"][-1].weight.zero_()  # LANG's logits (its decoded class) no longer depend on the sentence
        out = net(img, lang, state)
        other = net(img, lang + torch.randn_like(lang), state)
    assert torch.equal(out["outputs"]["LANG"], other["outputs"]["LANG"])
    on_language = net.token_index("language")
    for m in ("TAR2D", "TAR3D"):
        assert torch.all(out["attn"][m][..., on_language] == 0) != see_language, m
        unread = [net.token_index(n) for n in net.names if n != m and n not in policy.spec.module(m).inputs]
        assert torch.all(out["attn"][m][..., unread] == 0) != see_language, m
        assert torch.allclose(out["outputs"][m], other["outputs"][m], atol=1e-6) != see_language, m
    assert torch.all(out["attn"]["EE3D"][..., on_language] > 0)  # not a reader: sees the sentence
    assert not torch.allclose(out["outputs"]["CTRL"], other["outputs"]["CTRL"], atol=1e-4)


def test_class_readers_see_language_refusals(ds7):
    with pytest.raises(ValueError, match="name the modules in class_readers"):
        ModAttnConfig(device="cpu", class_readers_see_language=False)
    hears = {"modules": [
        {"name": "LANG", "inputs": ["language"], "target": "label.target_index"},
        {"name": "TAR2D", "inputs": ["LANG", "language", "image:target"], "target": "label.target_uv"},
        {"name": "CTRL", "inputs": ["TAR2D"], "target": "action"}]}
    with pytest.raises(ValueError, match=r"\['TAR2D'\]'s keys, but they declare 'language'"):
        _policy(ds7, class_readers=["TAR2D"], class_readers_see_language=False, hierarchy_json=json.dumps(hears))
