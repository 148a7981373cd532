"""experiments/compare.py: BC-Z, ModAttn and its ablations on one dataset (commands, refusals, report,
a tiny end-to-end run)."""

from __future__ import annotations

import importlib.util
import json
import statistics
import sys
from pathlib import Path

import pytest

from modattn_data.cli import run_command
from modattn_data.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("pick", "push", "putdown")
VARIANTS = ("bcz", "modattn", "no_attention", "no_modularity")


def _compare_module():
    spec = importlib.util.spec_from_file_location("compare_experiment", ROOT / "experiments" / "compare.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def compare():
    return _compare_module()


def _fake_dataset(root: Path, *, labelled: bool = True, size: int = 64, robot: str = "panda") -> Path:
    """meta/info.json of a labelled dataset, as far as compare.py reads it."""
    features = {"observation.images.workspace": {"dtype": "video", "shape": [size, size, 3]},
                "observation.state": {"dtype": "float32", "shape": [8],
                                      "info": {"modattn": {"recording": {"robot": robot, "render": {"samples": 4}}}}},
                "action": {"dtype": "float32", "shape": [7]}}
    if labelled:
        features["label.valid"] = {"dtype": "int64", "shape": [1]}
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"robot_type": robot, "total_episodes": 12, "total_frames": 1234,
                                                         "features": features}))
    return root


def _lines(printed: str) -> dict[str, str]:
    return dict(line.split(": ", 1) for line in printed.strip().splitlines())


# -- commands -----------------------------------------------------------------------------------------

def test_dry_run_prints_every_command_with_the_variants_flags(compare, tmp_path, capsys):
    out = tmp_path / "run"
    assert compare.main(["--out", str(out), "--dry-run"]) == 0
    lines = _lines(capsys.readouterr().out)
    assert not out.exists()  # a dry run writes nothing
    train = {v: lines[f"train_{v}_seed0"] for v in VARIANTS}
    assert list(lines)[:2] == ["record", "label"] and list(lines)[-1] == "report"
    assert len([k for k in lines if k.startswith("train_")]) == 8 and len([k for k in lines if k.startswith("eval_")]) == 8
    # seed by seed: every variant of seed 0 is trained and evaluated before seed 1
    order = list(lines)
    assert order.index("eval_no_modularity_seed0") < order.index("train_bcz_seed1")
    assert "--noise dart" in lines["record"] and "--episodes 400" in lines["record"] and "--camera-size 128" in lines["record"]
    assert f"--root {out / 'data' / 'panda_all'} --out {out / 'data' / 'panda_all_labeled'}" in lines["label"]
    common = ["OMP_NUM_THREADS=1", "--policy.preset=small", "--policy.image_size=128", "--policy.scheduler=cosine",
              "--policy.optimizer_lr=0.001", "--policy.augment_shift=0.04", "--policy.n_action_steps=5", "--steps=4000",
              "--batch_size=32", "--num_workers=2", "--policy.device=cpu", f"--dataset.root={out / 'data' / 'panda_all_labeled'}"]
    for v, cmd in train.items():
        assert all(flag in cmd.split() for flag in common), (v, cmd)
        assert f"--output_dir={out / 'train' / v / 'seed_0'}" in cmd and "--seed=0" in cmd
    assert "--policy.type=bcz" in train["bcz"] and "curriculum" not in train["bcz"]
    assert "supervised_attention" not in train["bcz"] and "hierarchical" not in train["bcz"]
    for v in ("modattn", "no_attention", "no_modularity"):
        assert "--policy.type=modattn" in train[v] and "--policy.curriculum_max_steps=300" in train[v]
    assert "supervised_attention" not in train["modattn"] and "hierarchical" not in train["modattn"]
    assert "--policy.supervised_attention=false" in train["no_attention"] and "hierarchical" not in train["no_attention"]
    assert "--policy.hierarchical=false" in train["no_modularity"] and "supervised_attention" not in train["no_modularity"]
    ev = lines["eval_no_attention_seed1"]
    assert f"--policy {out / 'train' / 'no_attention' / 'seed_1' / 'checkpoints' / '004000' / 'pretrained_model'}" in ev
    assert "--episodes-per-task 30 --seed 1 --instructions eval --workers 2 --device cpu" in ev
    assert f"--out {out / 'eval' / 'no_attention' / 'seed_1'}" in ev and "--max-steps" not in ev


def test_dry_run_with_a_dataset_and_the_paper_scale(compare, tmp_path, capsys):
    data = _fake_dataset(tmp_path / "lab", size=64)
    out = tmp_path / "run"
    assert compare.main(["--out", str(out), "--data", str(data), "--variants", "no_modularity", "bcz", "--seeds", "4",
                         "--steps", "7", "--max-steps", "9", "--dry-run"]) == 0
    lines = _lines(capsys.readouterr().out)
    assert list(lines) == ["train_no_modularity_seed4", "eval_no_modularity_seed4", "train_bcz_seed4", "eval_bcz_seed4",
                           "report"]  # no record / label with --data
    assert "--policy.image_size=64" in lines["train_bcz_seed4"] and f"--dataset.root={data}" in lines["train_bcz_seed4"]
    assert "--save_freq=7" in lines["train_bcz_seed4"] and "--steps=7" in lines["train_bcz_seed4"]
    assert "--render-samples 4 --max-steps 9 --out" in lines["eval_bcz_seed4"]  # the dataset's rendering
    assert "checkpoints/000007/pretrained_model" in lines["eval_bcz_seed4"]

    assert compare.main(["--out", str(out), "--scale", "paper", "--variants", "modattn", "--step", "train", "--dry-run"]) == 0
    lines = _lines(capsys.readouterr().out)
    assert list(lines) == ["train_modattn_seed0", "train_modattn_seed1", "train_modattn_seed2"]
    for cmd in lines.values():
        for flag in ("--policy.preset=paper", "--policy.image_size=224", "--policy.device=cuda", "--steps=30000"):
            assert flag in cmd.split()
    assert compare.main(["--out", str(out), "--scale", "paper", "--variants", "bcz", "--step", "data", "--dry-run"]) == 0
    lines = _lines(capsys.readouterr().out)
    assert "--episodes 1600" in lines["record"] and "--camera-size 224" in lines["record"]


def test_bad_options_are_refused_with_what_to_do(compare, tmp_path, capsys):
    def refused(argv: list[str]) -> str:
        assert run_command("compare", compare.main, [*argv, "--dry-run"]) == 2
        return capsys.readouterr().err

    err = refused(["--variants", "bcz", "transformer"])
    assert "unknown variant 'transformer'; valid variants: bcz, modattn, no_attention, no_modularity" in err
    assert "needs at least one training seed" in refused(["--seeds"])
    assert "needs at least one training seed" in refused(["--seeds=[]"])
    assert "valid variants: bcz" in refused(["--variants", "--seeds", "0"])
    assert "names a seed twice" in refused(["--seeds", "1", "1"])
    assert "--scale must be one of cpu, paper" in refused(["--scale", "gpu"])
    assert "--step must be all or one of data, train, eval, report" in refused(["--step", "ship"])
    assert "--steps must be >= 1" in refused(["--steps", "0"])
    assert "not a LeRobot dataset" in refused(["--data", str(tmp_path / "nothing")])
    raw = _fake_dataset(tmp_path / "raw", labelled=False)
    assert f"is not labelled (no label.valid feature): run `modattn-data label --root {raw}`" in refused(["--data", str(raw)])
    lab = _fake_dataset(tmp_path / "lab", size=64)
    assert "--camera-size 128 differs from the dataset's 64 px" in refused(["--data", str(lab), "--camera-size", "128"])
    assert "leave it out with --data" in refused(["--data", str(lab), "--episodes", "5"])
    assert "differs from the dataset's robot panda" in refused(["--data", str(lab), "--robot", "ur5e"])


# -- the report -------------------------------------------------------------------------------------------

def _episodes(successes: dict[str, int], per_task: int, modules: tuple | None) -> list[dict]:
    eps = []
    for task in TASKS:
        for i in range(per_task):
            ok = i < successes[task]
            tar, ee, disp = modules if modules else (None, None, None)
            eps.append({"task": task, "success": ok, "failure": None if ok else "grasp_failed", "TAR3D_cm": tar,
                        "EE3D_cm": ee, "DISP_cm": disp, "LANG_acc": 1.0 if modules else None})
    return eps


def _write_results(path: Path, seed: int, per_task: int, successes: dict[str, int], modules: tuple | None) -> dict:
    from modattn_data.eval.closed_loop import summarise

    summary = summarise(_episodes(successes, per_task, modules))
    summary.update(seed=seed, episodes_per_task=per_task, max_steps=None, instructions="eval", seconds=12.0)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"summary": summary, "episodes": []}))
    return summary


def test_report_from_synthetic_results(compare, tmp_path, capsys):
    from modattn_data.eval.stats import wilson_interval

    data, out, results = _fake_dataset(tmp_path / "lab"), tmp_path / "run", tmp_path / "results"
    argv = ["--out", str(out), "--data", str(data), "--results", str(results), "--variants", "bcz", "modattn",
            "--seeds", "0", "1", "--eval-episodes-per-task", "10", "--step", "report"]
    # results of seed 0 only: refused, naming the missing files and the commands that make them
    _write_results(out / "eval" / "bcz" / "seed_0" / "results.json", 0, 10, {"pick": 5, "push": 6, "putdown": 1}, None)
    _write_results(out / "eval" / "modattn" / "seed_0" / "results.json", 0, 10, {"pick": 7, "push": 9, "putdown": 2},
                   (2.0, 0.5, 3.0))
    assert run_command("compare", compare.main, argv) == 2
    err = capsys.readouterr().err
    assert "2 results files are missing" in err
    for v in ("bcz", "modattn"):
        assert str(out / "eval" / v / "seed_1" / "results.json") in err
    assert "modattn-data eval --policy" in err and "lerobot-train --policy.type=bcz" in err and "--seed=1" in err
    assert not results.exists()

    _write_results(out / "eval" / "bcz" / "seed_1" / "results.json", 1, 10, {"pick": 3, "push": 6, "putdown": 0}, None)
    _write_results(out / "eval" / "modattn" / "seed_1" / "results.json", 1, 10, {"pick": 8, "push": 10, "putdown": 4},
                   (4.0, 1.5, 5.0))
    paper = tmp_path / "paper.tex"
    paper.write_text("\\begin{table}\n\\caption{A caption.}\n\\begin{tabular}{c}\n\\toprule\n"
                     "h & a & b & c & d & e & f & g \\\\ \\midrule\n"
                     "BC-Z ~\\cite{x} & $1.0\\pm0.5$ & $2.0\\pm0.5$ & $3.0\\pm0.5$ & $4.0\\pm0.5$ & - & - & - \\\\\n"
                     "Ours (UR5 sim) & \\boldsymbol{$9.5\\pm1.5$} & $8.0\\pm1.0$ & $7.0\\pm1.0$ & $6.0\\pm1.0$ & "
                     "$2.24\\pm0.48$ & $0.51\\pm0.09$ & $2.42\\pm0.52$\n\\\\\\bottomrule\n\\end{tabular}\n"
                     "\\label{tab:simulation}\n\\end{table}\n")
    assert compare.main([*argv, "--paper", str(paper)]) == 0
    js = json.loads((results / "comparison.json").read_text())
    assert list(js["variants"]) == ["bcz", "modattn"]
    m = js["variants"]["modattn"]
    # overall: seed 0 18/30, seed 1 22/30
    assert m["success"]["overall"]["values"] == pytest.approx([18 / 30, 22 / 30])
    assert m["success"]["overall"]["mean"] == pytest.approx(20 / 30)
    assert m["success"]["overall"]["std"] == pytest.approx(statistics.stdev([18 / 30, 22 / 30]))
    assert (m["success"]["overall"]["min"], m["success"]["overall"]["max"]) == pytest.approx((18 / 30, 22 / 30))
    assert m["success"]["overall"]["pooled"] == {"successes": 40, "episodes": 60, "success_rate": pytest.approx(40 / 60),
                                                 "ci95": pytest.approx(list(wilson_interval(40, 60)))}
    assert m["success"]["putdown"]["mean"] == pytest.approx(0.3)
    assert m["success"]["putdown"]["pooled"]["ci95"] == pytest.approx(list(wilson_interval(6, 20)))
    assert m["modules"]["TAR3D_cm"]["mean"] == pytest.approx(3.0) and m["modules"]["EE3D_cm"]["std"] == pytest.approx(
        statistics.stdev([0.5, 1.5]))
    b = js["variants"]["bcz"]
    assert b["modules"] == {"TAR3D_cm": None, "EE3D_cm": None, "DISP_cm": None}
    assert b["success"]["pick"]["mean"] == pytest.approx(0.4) and b["failures"]["grasp_failed"] == 60 - 21
    assert js["target"]["overall"] == pytest.approx(20 / 30) and js["target"]["overall_met"] is True
    assert js["target"]["tasks_met"] is False  # put down 30%
    assert [r["name"] for r in js["paper"]["rows"]] == ["BC-Z", "Ours (UR5 sim)"]
    assert js["paper"]["rows"][1]["pick"] == {"mean": 9.5, "pm": 1.5} and js["paper"]["rows"][0]["TAR3D_cm"] is None
    assert js["dataset"]["episodes"] == 12 and js["dataset"]["render_samples"] == 4 and js["machine"]

    md = (results / "comparison.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| ModAttn (`modattn`)"))
    lo, hi = wilson_interval(40, 60)
    assert f"| 66.7 ± {100 * statistics.stdev([0.6, 22 / 30]):.1f} [{100 * lo:.1f}–{100 * hi:.1f}] |" in row
    assert row.endswith("| 3.00 ± 1.41 | 1.00 ± 0.71 | 4.00 ± 1.41 |")
    bcz_row = next(line for line in md.splitlines() if line.startswith("| BC-Z (`bcz`)"))
    assert bcz_row.endswith("| n/a | n/a | n/a |")
    assert "| **the paper**" in md and "| BC-Z | 1.0 ± 0.5 | 2.0 ± 0.5 | 3.0 ± 0.5 | 4.0 ± 0.5 | n/a | n/a | n/a |" in md
    assert (f"overall success 66.7% (mean over 2 seeds; pooled 95% interval {100 * lo:.1f}–{100 * hi:.1f}%) against "
            "the target of 60.0%: **met**") in md
    assert "| `modattn` | 1 | 8/10 (80.0) | 10/10 (100.0) | 4/10 (40.0) | 22/30 (73.3) | 4.00 | 1.50 | 5.00 |" in md

    # results of another evaluation are refused, not reported
    _write_results(out / "eval" / "bcz" / "seed_1" / "results.json", 1, 5, {"pick": 1, "push": 1, "putdown": 1}, None)
    assert run_command("compare", compare.main, argv) == 2
    assert "is of another evaluation: episodes_per_task 5 (expected 10)" in capsys.readouterr().err


def test_the_papers_table_is_read_from_its_source(compare):
    if not compare.PAPER_TEX.is_file():
        pytest.skip(f"no paper source at {compare.PAPER_TEX}")
    table = compare.paper_table(compare.PAPER_TEX)
    assert [r["variant"] for r in table["rows"]] == list(VARIANTS)
    ours = table["rows"][1]
    assert ours["name"] == "Ours (UR5 sim)" and ours["overall"]["mean"] == 82.4
    assert table["rows"][0]["overall"]["mean"] == 73.1 and table["rows"][0]["EE3D_cm"] is None
    assert all(r[k] is not None for r in table["rows"][1:] for k in ("TAR3D_cm", "EE3D_cm", "DISP_cm"))
    with pytest.raises(ConfigError, match="no table labelled tab:simulation"):
        compare.paper_table(ROOT / "README.md")


# -- a tiny end-to-end run ---------------------------------------------------------------------------------

@pytest.mark.slow
def test_tiny_comparison_end_to_end(compare, tmp_path, capsys):
    """Record 1 episode at 48 px, label it, train BC-Z and ModAttn 2 steps, evaluate each on 1 episode per
    task of at most 6 steps, report; a second call finds every step done."""
    out, results = tmp_path / "run", tmp_path / "results"
    argv = ["--out", str(out), "--results", str(results), "--variants", "bcz", "modattn", "--seeds", "0",
            "--episodes", "1", "--workers", "1", "--camera-size", "48", "--steps", "2", "--batch-size", "4",
            "--num-workers", "0", "--eval-episodes-per-task", "1", "--max-steps", "6", "--eval-workers", "1"]
    assert compare.main(argv) == 0
    assert "wrote" in capsys.readouterr().out
    js = json.loads((results / "comparison.json").read_text())
    assert list(js["variants"]) == ["bcz", "modattn"]
    for v, row in js["variants"].items():
        assert row["success"]["overall"]["pooled"]["episodes"] == 3
        assert all(row["success"][t]["pooled"]["episodes"] == 1 for t in TASKS)
    assert js["variants"]["bcz"]["modules"]["TAR3D_cm"] is None
    assert 0 < js["variants"]["modattn"]["modules"]["TAR3D_cm"]["mean"] < 500
    assert js["dataset"]["episodes"] == 1 and js["dataset"]["recorded_here"] is True and js["dataset"]["camera_size"] == 48
    steps = js["steps"]
    assert list(steps) == ["record", "label", "train_bcz_seed0", "eval_bcz_seed0", "train_modattn_seed0",
                           "eval_modattn_seed0"]
    assert "--noise dart" in steps["record"]["command"] and steps["record"]["seconds"] > 0
    assert "--policy.type=bcz" in steps["train_bcz_seed0"]["command"]
    assert steps["train_modattn_seed0"]["shown"].startswith("OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1 lerobot-train")
    assert "--policy.curriculum_max_steps=300" in steps["train_modattn_seed0"]["command"]
    assert "modattn-data eval" in steps["eval_bcz_seed0"]["shown"] and "--max-steps 6" in steps["eval_bcz_seed0"]["command"]
    md = (results / "comparison.md").read_text()
    assert "| BC-Z (`bcz`) |" in md and "| ModAttn (`modattn`) |" in md and "| n/a | n/a | n/a |" in md
    assert "against the target of 60.0%" in md and "--policy.type=bcz" in md and "| train_modattn_seed0 |" in md

    # everything is there: a second call runs nothing and writes the same figures
    before = json.loads((out / "steps.json").read_text())
    assert compare.main(argv) == 0
    assert json.loads((out / "steps.json").read_text()) == before
    assert json.loads((results / "comparison.json").read_text())["variants"] == js["variants"]
    # a dry run of the same now shows every step done (training would resume from its checkpoint)
    capsys.readouterr()
    assert compare.main([*argv, "--dry-run"]) == 0
    lines = _lines(capsys.readouterr().out)
    assert [k for k in lines if k != "report"] == [f"{name} (done, skipped)" for name in steps]
    assert "--resume=true" in lines["train_bcz_seed0 (done, skipped)"]
    # the recorded dataset as --data: its 48 px are read from it
    assert compare.main(["--out", str(tmp_path / "other"), "--data", str(out / "data" / "panda_all_labeled"),
                         "--variants", "bcz", "--seeds", "0", "--step", "train", "--dry-run"]) == 0
    assert "--policy.image_size=48" in _lines(capsys.readouterr().out)["train_bcz_seed0"]
