"""experiments/transfer.py: its commands (--dry-run), its refusals, the fine-tunes it runs on tiny
recordings (a 1-episode Kinova3 source, a 1-episode UR5e target, 48 px, 2 training steps) — the
joint encoder re-created for 6 joints, LANG / TAR2D / TAR3D bit-identical to the source, a re-trained
module changed, BC-Z's state encoder re-created — and the report and figure from results files."""

from __future__ import annotations

import importlib.util
import json
import shlex
import shutil
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from modattn_data.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("transfer_experiment", ROOT / "experiments" / "transfer.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


transfer = _module()


def _dry_run(capsys, *argv) -> dict[str, list[str]]:
    """{job name: its argv} of the commands `--dry-run` prints."""
    assert transfer.main(["--dry-run", *argv]) == 0
    out = capsys.readouterr().out
    jobs = {}
    for line in out.splitlines():
        name, sep, cmd = line.partition(": ")
        if sep and (name.startswith("train_") or name.startswith(("record_", "label_", "eval_"))):
            jobs[name.split(" ")[0]] = shlex.split(cmd)
    assert "estimated time on 2 idle CPU cores" in out and "  all: " in out
    return jobs


def _flag(cmd: list[str], name: str) -> str | None:
    hits = [a.split("=", 1)[1] for a in cmd if a.startswith(f"--{name}=")]
    assert len(hits) <= 1, (name, hits)
    return hits[0] if hits else None


# -- the commands -------------------------------------------------------------------------------------
def test_dry_run_commands(tmp_path, capsys):
    out = tmp_path / "run"
    jobs = _dry_run(capsys, "--out", str(out), "--targets=ur5e,panda", "--demos", "80", "160")
    assert not out.exists(), "--dry-run wrote something"
    src_modattn = out / "train" / "source" / "modattn" / "checkpoints" / "004000" / "pretrained_model"
    src_bcz = out / "train" / "source" / "bcz" / "checkpoints" / "004000" / "pretrained_model"
    assert "--robot" in jobs["record_kinova3"] and jobs["record_kinova3"][jobs["record_kinova3"].index("--robot") + 1] == "kinova3"
    rec = jobs["record_ur5e"]
    assert rec[rec.index("--episodes") + 1] == "160" and rec[rec.index("--noise") + 1] == "dart"
    assert _flag(jobs["train_source_modattn"], "policy.type") == "modattn"
    assert _flag(jobs["train_source_bcz"], "policy.type") == "bcz"
    assert _flag(jobs["train_source_modattn"], "dataset.episodes") is None  # the whole source recording
    for robot in ("ur5e", "panda"):  # panda has the source's joint count: PROPRIO is re-initialised all the same
        for k in (80, 160):
            ft = jobs[f"train_{robot}_modattn_finetune_k{k}"]
            assert _flag(ft, "policy.path") == str(src_modattn) and _flag(ft, "policy.type") is None
            assert _flag(ft, "policy.freeze_modules") == '["LANG","TAR2D","TAR3D"]'
            assert _flag(ft, "policy.reinit_modules") == '["PROPRIO"]'
            assert _flag(ft, "dataset.episodes") == "[" + ",".join(map(str, range(k))) + "]"
            assert _flag(ft, "dataset.root") == str(out / "data" / f"{robot}_target_labeled")
            assert _flag(ft, "steps") == "1500"
            bcz = jobs[f"train_{robot}_bcz_finetune_k{k}"]
            assert _flag(bcz, "policy.path") == str(src_bcz)
            assert _flag(bcz, "policy.freeze_modules") is None  # every BC-Z tensor is trained
            assert _flag(bcz, "policy.reinit_modules") == '["PROPRIO"]'
            assert _flag(bcz, "dataset.episodes") == _flag(ft, "dataset.episodes")
            scratch = jobs[f"train_{robot}_modattn_scratch_k{k}"]
            assert _flag(scratch, "policy.type") == "modattn" and _flag(scratch, "policy.path") is None
            assert _flag(scratch, "policy.freeze_modules") is None and _flag(scratch, "policy.reinit_modules") is None
            assert _flag(scratch, "dataset.episodes") == _flag(ft, "dataset.episodes") and _flag(scratch, "steps") == "4000"
            ev = jobs[f"eval_{robot}_modattn_finetune_k{k}"]
            assert ev[ev.index("--robot") + 1] == robot and ev[ev.index("--episodes-per-task") + 1] == "15"
            assert ev[ev.index("--policy") + 1] == str(out / "train" / robot / "modattn_finetune" / f"k{k}" / "checkpoints"
                                                          / "001500" / "pretrained_model")
    assert "eval_kinova3_source_modattn" in jobs and "eval_kinova3_source_bcz" in jobs
    for ev in (jobs["eval_kinova3_source_modattn"], jobs["eval_panda_bcz_finetune_k80"]):  # the checkpoints' own chunks
        assert "--n-action-steps" not in ev and "--temporal-ensemble-coeff" not in ev

    ens = _dry_run(capsys, "--out", str(out), "--targets", "panda", "--demos", "80", "--eval-ensemble-coeff", "0.01")
    # their own step names too: an ensembled evaluation never overwrites a chunked one's log and step record
    assert "eval_panda_bcz_finetune_k80" not in ens and "eval_kinova3_source_modattn" not in ens
    for name, folder in (("eval_panda_bcz_finetune_k80_ensemble0.01", out / "eval" / "panda" / "bcz_finetune" / "k80_ensemble0.01"),
                         ("eval_kinova3_source_modattn_ensemble0.01", out / "eval" / "kinova3" / "source_modattn_ensemble0.01")):
        ev = ens[name]
        assert ev[ev.index("--n-action-steps") + 1] == "1" and ev[ev.index("--temporal-ensemble-coeff") + 1] == "0.01"
        assert ev[ev.index("--out") + 1] == str(folder)  # never mistaken for an evaluation with chunks

    kept = _dry_run(capsys, "--out", str(out), "--keep-proprio", "--targets", "panda", "--demos", "80")
    assert _flag(kept["train_panda_modattn_finetune_k80"], "policy.reinit_modules") is None
    assert _flag(kept["train_panda_modattn_finetune_k80"], "policy.freeze_modules") == '["LANG","TAR2D","TAR3D"]'
    assert _flag(kept["train_panda_bcz_finetune_k80"], "policy.reinit_modules") is None

    only = _dry_run(capsys, "--out", str(out), "--methods", "modattn_scratch", "--step", "source")
    assert only == {}  # no fine-tune: no source training
    assert transfer.main(["--dry-run", "--out", str(out), "--scale", "paper", "--step", "source"]) == 0
    printed = capsys.readouterr().out
    assert "--policy.preset=paper" in printed and "--policy.image_size=224" in printed and "--policy.device=cuda" in printed
    assert "estimated time" not in printed


@pytest.mark.parametrize("argv,match", [
    (["--targets", "ur5x"], r"unknown robot 'ur5x'; valid robots: panda, ur5e, kinova3"),
    (["--targets", "ur5e", "kinova3"], r"--targets names the source robot kinova3"),
    (["--targets", "ur5e", "ur5e"], r"--targets names a robot twice"),
    (["--source", "jaco"], r"robot 'jaco' is not supported"),
    (["--demos", "80", "400", "--target-episodes", "320"],
     r"--demos 400 is more than the 320 demonstrations recorded per target robot \(--target-episodes\)"),
    (["--demos", "0"], r"--demos must be distinct numbers >= 1"),
    (["--methods", "bcz"], r"unknown method 'bcz'; valid methods: modattn_finetune, bcz_finetune, modattn_scratch"),
    (["--scale", "gpu"], r"--scale must be one of cpu, paper"),
    (["--step", "train"], r"--step must be all or one of record, label, source, finetune, scratch, eval, report, ship"),
    (["--finetune-steps", "0"], r"--finetune-steps must be >= 1"),
    (["--eval-ensemble-coeff", "-0.1"], r"--eval-ensemble-coeff must be >= 0"),
])
def test_bad_inputs(argv, match, tmp_path):
    with pytest.raises(ConfigError, match=match):
        transfer.main(["--dry-run", "--out", str(tmp_path / "run"), *argv])


def test_module_names_are_the_policies():
    from modattn_data.hierarchy import default_hierarchy
    from modattn_train.configuration_bcz import REINIT_GROUPS
    from modattn_train.configuration_modattn import ENCODER_GROUPS

    assert transfer.PROPRIO in ENCODER_GROUPS and transfer.PROPRIO in REINIT_GROUPS
    assert set(transfer.FROZEN) <= set(default_hierarchy().module_names)


# A run small enough for a test: the two fine-tunes of one source and one target demonstration at
# 48 px, 2 training steps each, 3 evaluation episodes of 3 steps.
TINY = ["--targets", "ur5e", "--demos", "1", "--episodes", "1", "--target-episodes", "1", "--camera-size", "48",
        "--steps", "2", "--finetune-steps", "2", "--scratch-steps", "2", "--batch-size", "4", "--num-workers", "0",
        "--save-freq", "2", "--eval-episodes-per-task", "1", "--max-steps", "3", "--workers", "1", "--eval-workers", "1",
        "--methods", "modattn_finetune", "bcz_finetune"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("transfer") / "run"
    argv = ["--out", str(out), *TINY]
    for step in ("record", "label", "source", "finetune"):
        assert transfer.main([*argv, "--step", step]) == 0, step
    return out, argv


def _ckpt(out: Path, *parts: str) -> Path:
    return out.joinpath("train", *parts, "checkpoints", "000002", "pretrained_model")


def test_modattn_finetune_freezes_and_recreates(tiny):
    from modattn_train.modeling_modattn import ModAttnPolicy

    out, _ = tiny
    src, ft = _ckpt(out, "source", "modattn"), _ckpt(out, "ur5e", "modattn_finetune", "k1")
    a, b = load_file(src / "model.safetensors"), load_file(ft / "model.safetensors")
    # the joint encoder takes UR5e's state (6 joints + gripper), the source's Kinova3's (7 + gripper)
    assert a["net.proprio.0.weight"].shape[1] == transfer.state_size("kinova3") == 8
    assert b["net.proprio.0.weight"].shape[1] == transfer.state_size("ur5e") == 7
    assert a.keys() == b.keys()
    policy = ModAttnPolicy.from_pretrained(ft)
    assert policy.config.robot_state_feature.shape == (7,) and policy.net.proprio[0].in_features == 7
    assert policy.config.freeze_modules == ["LANG", "TAR2D", "TAR3D"]

    def keys(name: str) -> list[str]:
        prefixes = policy._group_prefixes(name)
        return [k for k in a if any(k == p or k.startswith(p) for p in prefixes)]

    for name in transfer.FROZEN:
        frozen = keys(name)
        assert frozen, f"no tensors of {name}"
        for k in frozen:
            assert torch.equal(a[k], b[k]), f"frozen {name} tensor {k} changed"
    # EE2D, the first stage of the restarted curriculum, was trained
    assert any(not torch.equal(a[k], b[k]) for k in keys("EE2D")), "EE2D did not change"
    # the trained joint encoder is what the checkpoint loads (reinit_modules cleared after the fine-tune)
    assert json.loads((ft / "config.json").read_text())["reinit_modules"] == []
    assert json.loads((ft / "train_config.json").read_text())["policy"]["reinit_modules"] == []
    sd = policy.state_dict()
    for k in b:
        assert torch.equal(sd[k], b[k]), f"{k} differs from the fine-tuned file"
    # what ran: the script's fine-tune command, and the transfer it logged
    steps = json.loads((out / "steps.json").read_text())
    cmd = shlex.split(steps["train_ur5e_modattn_finetune_k1"]["command"])
    assert f"--policy.path={src}" in cmd and '--policy.reinit_modules=["PROPRIO"]' in cmd
    assert '--policy.freeze_modules=["LANG","TAR2D","TAR3D"]' in cmd and "--dataset.episodes=[0]" in cmd
    log = (out / "logs" / "train_ur5e_modattn_finetune_k1.log").read_text()
    assert "the dataset's robot has 7 state dims, the checkpoint's 8" in log


def test_bcz_finetune_recreates_the_state_encoder(tiny):
    from modattn_train.modeling_bcz import BCZPolicy

    out, _ = tiny
    src, ft = _ckpt(out, "source", "bcz"), _ckpt(out, "ur5e", "bcz_finetune", "k1")
    a, b = load_file(src / "model.safetensors"), load_file(ft / "model.safetensors")
    assert a.keys() == b.keys()
    assert a["net.proprio.0.weight"].shape[1] == 8 and b["net.proprio.0.weight"].shape[1] == 7
    assert {k for k in a if a[k].shape != b[k].shape} == {"net.proprio.0.weight"}
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("net.head.")), "BC-Z's head was not trained"
    policy = BCZPolicy.from_pretrained(ft)
    assert policy.config.robot_state_feature.shape == (7,) and policy.config.reinit_modules == []
    log = (out / "logs" / "train_ur5e_bcz_finetune_k1.log").read_text()
    assert "the dataset's robot has 7 state dims, the checkpoint's 8" in log


def test_refusals_on_the_recordings(tiny, tmp_path):
    out, argv = tiny
    # more demonstrations than the labelled target recording has
    with pytest.raises(ConfigError, match=r"has 1 episode; --demos 2 needs 2: record more"):
        transfer.main([*argv, "--demos", "2", "--target-episodes", "2", "--step", "finetune"])
    # a missing evaluation: the report names the file and the commands that make it
    with pytest.raises(ConfigError, match=r"(?s)cannot write the report: 2 results files are missing:.*made by: "
                                          r"modattn-data eval .*modattn_finetune/k1 --quiet"):
        transfer.main([*argv, "--eval-source", "false", "--step", "report", "--results", str(tmp_path / "res")])


def test_an_extended_target_recording_is_labelled_again(tiny, tmp_path, capsys):
    """A larger --target-episodes extends the recording (--resume) and the label step relabels it
    instead of keeping the smaller labelled copy."""
    out, argv = tiny
    copy = tmp_path / "run"
    shutil.copytree(out / "data", copy / "data", ignore=shutil.ignore_patterns("*_source*"))
    args = [a if a != str(out) else str(copy) for a in argv]
    args = [*args, "--demos", "1", "2", "--target-episodes", "2", "--methods", "modattn_scratch"]
    labelled = copy / "data" / "ur5e_target_labeled"
    assert transfer.recorded_episodes(labelled) == 1

    def shown() -> str:
        capsys.readouterr()
        assert transfer.main(["--dry-run", *args]) == 0
        return capsys.readouterr().out

    before = shown()
    assert "record_ur5e: " in before and " --episodes 2 " in before and "--resume" in before
    assert "label_ur5e: " in before  # to run, not "(done: skipped)"
    assert transfer.main([*args, "--step", "record"]) == 0
    assert transfer.recorded_episodes(copy / "data" / "ur5e_target") == 2
    assert transfer.main([*args, "--step", "label"]) == 0
    assert transfer.recorded_episodes(labelled) == 2
    after = shown()
    assert "record_ur5e (done: skipped)" in after and "label_ur5e (done: skipped)" in after


def test_eval_of_a_finetuned_checkpoint(tiny, tmp_path):
    out, argv = tiny
    args = [*argv, "--methods", "modattn_finetune", "--eval-source", "false"]
    assert transfer.main([*args, "--step", "eval"]) == 0
    res = json.loads((out / "eval" / "ur5e" / "modattn_finetune" / "k1" / "results.json").read_text())
    assert res["summary"]["robot"] == "ur5e" and res["summary"]["episodes"] == 3
    assert all(e["steps"] == 3 for e in res["episodes"])
    assert transfer.main([*args, "--step", "report", "--results", str(tmp_path / "res")]) == 0
    md = (tmp_path / "res" / "transfer.md").read_text()
    assert "## UR5e (6 joints; 1 demonstrations recorded, seed 1)" in md


def test_ship_the_source_checkpoints(tiny, tmp_path, capsys):
    out, argv = tiny
    dst = tmp_path / "checkpoints"
    assert transfer.main([*argv, "--step", "ship", "--ship-to", str(dst)]) == 0
    printed = capsys.readouterr().out
    for t in ("modattn", "bcz"):
        shipped = dst / f"kinova3_{t}_small"
        assert f"wrote {shipped}" in printed
        assert (shipped / "model.safetensors").read_bytes() == (_ckpt(out, "source", t) / "model.safetensors").read_bytes()
        readme = (shipped / "README.md").read_text()
        assert f"lerobot-train --policy.type={t}" in readme and "modattn-data record --robot kinova3" in readme
        assert transfer.file_sha256(shipped / "model.safetensors") in readme
    # what was shipped is a source to fine-tune from
    given = ["--source-modattn", str(dst / "kinova3_modattn_small"), "--source-bcz", str(dst / "kinova3_bcz_small")]
    jobs = _dry_run(capsys, "--out", str(tmp_path / "fresh"), *TINY, *given)
    assert _flag(jobs["train_ur5e_modattn_finetune_k1"], "policy.path") == str(dst / "kinova3_modattn_small")
    with pytest.raises(ConfigError, match=r"was given \(--source-modattn\), not trained by this run"):
        transfer.main([*argv, *given, "--step", "ship", "--ship-to", str(dst)])


@pytest.mark.parametrize("policy_type", ["modattn", "bcz"])
def test_the_shipped_source_checkpoints(policy_type):
    """checkpoints/kinova3_<type>_small: what --source-<type> takes, the file its README names, and a
    policy of Kinova3's state (7 joints + gripper)."""
    from modattn_train.modeling_bcz import BCZPolicy
    from modattn_train.modeling_modattn import ModAttnPolicy

    folder = ROOT / "checkpoints" / f"kinova3_{policy_type}_small"
    assert transfer.given_source(str(folder), policy_type, "kinova3") == str(folder)
    readme = (folder / "README.md").read_text()
    assert f"SHA-256: {transfer.file_sha256(folder / 'model.safetensors')}" in readme
    assert f"lerobot-train --policy.type={policy_type}" in readme
    policy = {"modattn": ModAttnPolicy, "bcz": BCZPolicy}[policy_type].from_pretrained(folder)
    assert policy.config.robot_state_feature.shape == (transfer.state_size("kinova3"),)


# -- the report and the figure from results files -----------------------------------------------------
def _summary(robot: str, successes: list[int], per_task: int, modules: bool) -> dict:
    from modattn_data.eval.stats import wilson_interval

    def group(k: int, n: int) -> dict:
        return {"episodes": n, "successes": k, "success_rate": k / n, "success_ci95": list(wilson_interval(k, n))}

    tasks = {t: group(k, per_task) for t, k in zip(transfer.TASKS, successes, strict=True)}
    total = group(sum(successes), 3 * per_task)
    cm = {"TAR3D_cm": 4.5, "EE3D_cm": 1.25, "DISP_cm": 5.0, "LANG_acc": 1.0} if modules else \
        {"TAR3D_cm": None, "EE3D_cm": None, "DISP_cm": None, "LANG_acc": None}
    return {**total, "tasks": tasks, "failures": {"never_reached": 3 * per_task - sum(successes), "timeout": 0}, **cm,
            "robot": robot, "seed": 0, "episodes_per_task": per_task, "max_steps": None, "instructions": "eval",
            "seconds": 60.0}


def test_report_and_plot_from_results_files(tmp_path, capsys):
    out, res = tmp_path / "run", tmp_path / "results"
    argv = ["--out", str(out), "--results", str(res), "--targets", "ur5e,panda", "--demos", "80", "160",
            "--eval-episodes-per-task", "5"]
    tr = transfer.Transfer(transfer.parse_config(transfer.TransferConfig, transfer._comma_lists(argv)).resolve())
    files = {}
    for i, job in enumerate(j for j in tr.plan("eval")):
        modules = job.method != "bcz_finetune" and job.method != "source_bcz"
        s = _summary(job.robot, [i % 6, (i + 1) % 6, i % 3], 5, modules)
        job.done.parent.mkdir(parents=True)
        job.done.write_text(json.dumps({"summary": s, "episodes": []}))
        files[(job.robot, job.method, job.demos)] = s
    assert len(files) == 2 + 2 * 2 * 3

    assert transfer.main([*argv, "--step", "report"]) == 0
    assert capsys.readouterr().out.count("wrote ") == 3
    data = json.loads((res / "transfer.json").read_text())
    assert len(data["points"]) == 12 and set(data["source"]) == {"modattn", "bcz"}
    for p in data["points"]:
        s = files[(p["robot"], p["method"], p["demos"])]
        assert (p["successes"], p["episodes"], p["success_ci95"]) == (s["successes"], s["episodes"], s["success_ci95"])
        assert p["TAR3D_cm"] == (None if p["method"] == "bcz_finetune" else 4.5)
    assert data["training"]["frozen_modattn"] == ["LANG", "TAR2D", "TAR3D"] and data["training"]["reinit"] == ["PROPRIO"]
    md = (res / "transfer.md").read_text()
    p = next(p for p in data["points"] if p["robot"] == "panda" and p["method"] == "bcz_finetune" and p["demos"] == 160)
    lo, hi = p["success_ci95"]
    assert f"{p['successes']}/15 ({100 * p['success_rate']:.1f}%; {100 * lo:.1f}%–{100 * hi:.1f}%)" in md
    assert "## UR5e (6 joints" in md and "## Panda (7 joints" in md and "![success against target demonstrations](transfer.png)" in md
    assert "| ModAttn, fine-tuned | 80 |" in md and "4.50 | 1.25 | 5.00" in md
    assert "The source policies on Kinova3 (reference)" in md
    assert "Actions: each checkpoint's own chunks (`n_action_steps`: 5 for the policies" in md
    png = (res / "transfer.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    h, w = matplotlib.image.imread(res / "transfer.png").shape[:2]
    assert w > 1.8 * h  # two panels side by side

    # a results file of another evaluation is refused, a missing one named
    bad = tr.results_file("panda", "modattn_scratch", 80)
    summary = json.loads(bad.read_text())
    summary["summary"]["seed"] = 3
    bad.write_text(json.dumps(summary))
    with pytest.raises(ConfigError, match=r"is of another evaluation: seed 3 \(expected 0\)"):
        transfer.main([*argv, "--step", "report"])
    bad.unlink()
    with pytest.raises(ConfigError, match=r"1 results file is missing:\n  .*panda/modattn_scratch/k80/results.json\n"
                                          r"    made by: modattn-data eval"):
        transfer.main([*argv, "--step", "report", "--keep-previous", "false"])
    # by default the earlier report's point stands in for the missing file
    assert transfer.main([*argv, "--step", "report"]) == 0
    kept = json.loads((res / "transfer.json").read_text())
    assert len(kept["points"]) == 12


def _write_results(tr, demos_seen: dict) -> None:
    """A results.json for every evaluation of `tr` (successes varied by job), recorded in `demos_seen`."""
    for i, job in enumerate(tr.plan("eval")):
        s = _summary(job.robot, [i % 6, (i + 2) % 6, i % 4], 5, job.method not in ("bcz_finetune", "source_bcz"))
        job.done.parent.mkdir(parents=True, exist_ok=True)
        job.done.write_text(json.dumps({"summary": s, "episodes": []}))
        demos_seen[(job.robot, job.method, job.demos)] = s["successes"]


def test_report_keeps_the_points_of_an_earlier_run(tmp_path, capsys):
    """A curve made in two runs (k = 80, then k = 160 in a fresh folder): the second report keeps the
    first's points, names the run of each, and drops them when a setting differs."""
    res = tmp_path / "results"
    common = ["--results", str(res), "--targets", "ur5e", "--eval-episodes-per-task", "5"]
    first = ["--out", str(tmp_path / "run_a"), "--demos", "80", *common]
    second = ["--out", str(tmp_path / "run_b"), "--demos", "160", "--eval-source", "false", *common]
    seen: dict = {}
    for argv in (first, second):
        cfg = transfer.parse_config(transfer.TransferConfig, transfer._comma_lists(argv)).resolve()
        _write_results(transfer.Transfer(cfg), seen)
    assert transfer.main([*first, "--step", "report"]) == 0
    assert transfer.main([*second, "--step", "report"]) == 0
    capsys.readouterr()
    data = json.loads((res / "transfer.json").read_text())
    assert [(p["demos"], p["method"]) for p in data["points"]] == [(k, m) for k in (80, 160) for m in transfer.METHODS]
    for p in data["points"]:
        assert p["successes"] == seen[(p["robot"], p["method"], p["demos"])]
        assert p["run"]["invocation"] == "python experiments/transfer.py " + shlex.join(
            [*(first if p["demos"] == 80 else second), "--step", "report"])
    assert data["config"]["demos"] == [80, 160] and set(data["source"]) == {"modattn", "bcz"}
    assert data["source"]["modattn"]["run"] == data["points"][0]["run"]
    md = (res / "transfer.md").read_text()
    assert "| 80 | " in md and "| 160 | " in md and "## Runs" in md
    assert f"`python experiments/transfer.py {shlex.join([*first, '--step', 'report'])}`" in md
    assert "ModAttn on Kinova3 (source)" in md and "UR5e k = 160 BC-Z, fine-tuned" in md

    # another setting: the earlier points are not of this curve
    other = [*second, "--finetune-steps", "1000"]
    cfg = transfer.parse_config(transfer.TransferConfig, transfer._comma_lists(other)).resolve()
    transfer.Transfer(cfg).results_file("ur5e", "modattn_finetune", 160).unlink()  # only k = 160 scratch and BC-Z left
    with pytest.raises(ConfigError, match=r"1 results file is missing:\n  .*ur5e/modattn_finetune/k160/results.json"):
        transfer.main([*other, "--step", "report"])
    assert transfer.main([*second, "--step", "report", "--keep-previous", "false", "--methods", "bcz_finetune"]) == 0
    alone = json.loads((res / "transfer.json").read_text())
    assert [(p["demos"], p["method"]) for p in alone["points"]] == [(160, "bcz_finetune")] and alone["source"] == {}


def _fake_checkpoint(folder: Path, policy_type: str, state: int) -> Path:
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(
        {"type": policy_type, "input_features": {"observation.state": {"type": "STATE", "shape": [state]}}}))
    return folder


def test_given_source_checkpoints(tmp_path, capsys):
    out = tmp_path / "run"
    src = _fake_checkpoint(tmp_path / "kinova3_modattn", "modattn", 8)
    bcz = _fake_checkpoint(tmp_path / "kinova3_bcz", "bcz", 8)
    jobs = _dry_run(capsys, "--out", str(out), "--demos", "80", "--source-modattn", str(src), "--source-bcz", str(bcz))
    # nothing of the source robot is recorded, labelled or trained; the given checkpoints are fine-tuned and evaluated
    assert not [n for n in jobs if "kinova3" in n and not n.startswith("eval_")] and "train_source_modattn" not in jobs
    assert _flag(jobs["train_ur5e_modattn_finetune_k80"], "policy.path") == str(src)
    assert _flag(jobs["train_ur5e_bcz_finetune_k80"], "policy.path") == str(bcz)
    ev = jobs["eval_kinova3_source_modattn"]
    assert ev[ev.index("--policy") + 1] == str(src) and ev[ev.index("--robot") + 1] == "kinova3"
    # one given: the other is trained, so the source robot is recorded
    half = _dry_run(capsys, "--out", str(out), "--demos", "80", "--source-modattn", str(src))
    assert "record_kinova3" in half and "train_source_bcz" in half and "train_source_modattn" not in half
    for argv, match in [
        (["--source-modattn", str(bcz)], r"--source-modattn .* is a 'bcz' checkpoint; --source-modattn takes a modattn one"),
        (["--source-bcz", str(tmp_path / "nowhere")], r"--source-bcz .*nowhere: no config.json there"),
        (["--source-modattn", str(_fake_checkpoint(tmp_path / "ur5e_modattn", "modattn", 7))],
         r"trained on 7 state entries; the source robot kinova3 has 8"),
    ]:
        with pytest.raises(ConfigError, match=match):
            transfer.main(["--dry-run", "--out", str(out), *argv])
