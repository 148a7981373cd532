"""experiments/cpu_scale.py: its evaluations of each recipe stage, the report, and its step record."""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import pytest  # noqa: E402

from experiments.cpu_scale import CpuScaleConfig, Experiment, write_report  # noqa: E402
from modattn_data.errors import ConfigError  # noqa: E402
from modattn_data.eval.closed_loop import summarise  # noqa: E402


def _results(folder: Path, successes: dict[str, int], ensemble: bool) -> None:
    """A results.json of 4 episodes per task with the given successes per task."""
    episodes = []
    for task, k in successes.items():
        for j in range(4):
            ok = j < k
            episodes.append({"index": len(episodes), "task": task, "success": ok,
                             "failure": None if ok else "grasp_failed", "TAR3D_cm": 2.0, "EE3D_cm": 0.5,
                             "DISP_cm": 2.5, "LANG_acc": 1.0})
    s = summarise(episodes)
    s["action_execution"] = {"n_action_steps": 1 if ensemble else 5, "temporal_ensemble_coeff": 0.01 if ensemble else None}
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps({"summary": s, "episodes": episodes}))


def test_eval_runs_and_the_report_of_the_stages(tmp_path):
    cfg = CpuScaleConfig(out=str(tmp_path / "run"), dagger_rounds=1, eval_ensemble=True, results=str(tmp_path / "res"))
    exp = Experiment(cfg)
    runs = exp.eval_runs()
    assert [r[0] for r in runs] == ["eval", "eval_dagger_1", "eval_dagger_1_ensemble"]
    assert runs[2][3] == ["--n-action-steps", "1", "--temporal-ensemble-coeff", "0.01"] and runs[0][3] == []
    assert [r[0] for r in exp.eval_runs(every_ensemble=True)] == ["eval", "eval_base_ensemble", "eval_dagger_1",
                                                                  "eval_dagger_1_ensemble"]
    ev = exp.out / "eval"
    _results(ev / "final", {"pick": 1, "push": 2, "putdown": 0}, False)
    _results(ev / "dagger_1", {"pick": 2, "push": 2, "putdown": 0}, False)
    _results(ev / "dagger_1_ensemble", {"pick": 3, "push": 3, "putdown": 1}, True)
    md, js = write_report(exp, Path(cfg.results))
    data = json.loads(js.read_text())
    # the final evaluation is the last stage as trained, not the ensembling run
    assert data["eval"]["successes"] == 4
    assert [(st["checkpoint"], st["successes"]) for st in data["eval_stages"]] == [
        ("base", 3), ("dagger_1", 4), ("dagger_1, temporal ensembling", 7)]
    text = md.read_text()
    assert "| base | chunks of 5 | 3/12 (25.0%) |" in text
    assert "| dagger_1, temporal ensembling | ensemble, coeff 0.01 | 7/12 (58.3%) |" in text
    assert "| 3/4 | 3/4 | 1/4 |" in text


def test_steps_of_another_call_are_kept(tmp_path):
    """Two calls of the script at once (say, an eval while a DAgger round records) both record
    their steps: each merges the step record on disk before writing it."""
    out = tmp_path / "run"
    a, b = Experiment(CpuScaleConfig(out=str(out))), Experiment(CpuScaleConfig(out=str(out)))
    a.run("first", [sys.executable, "-c", "pass"])
    b.run("second", [sys.executable, "-c", "pass"])
    a.run("third", [sys.executable, "-c", "pass"])
    state = json.loads((out / "steps.json").read_text())
    assert set(state) == {"first", "second", "third"} and state["second"]["seconds"] >= 0
    # a skipped step keeps the command that ran, not the one asked for now
    done = tmp_path / "done"
    done.write_text("")
    a.run("first", [sys.executable, "-c", "print(1)"], done=done)
    assert json.loads((out / "steps.json").read_text())["first"]["command"].endswith("-c pass")


def test_ship_stage(tmp_path):
    """--ship-stage ships an earlier stage than the last (one that evaluated better); the report says
    which, with its figure; a stage the recipe does not have is refused."""
    with pytest.raises(ConfigError, match="--ship-stage must be one of base, dagger_1"):
        CpuScaleConfig(out=str(tmp_path / "run"), dagger_rounds=1, ship_stage="dagger_2").validate()
    cfg = CpuScaleConfig(out=str(tmp_path / "run"), dagger_rounds=1, ship_stage="base", results=str(tmp_path / "res"))
    cfg.validate()
    exp = Experiment(cfg)
    _results(exp.out / "eval" / "final", {"pick": 3, "push": 2, "putdown": 1}, False)
    _results(exp.out / "eval" / "dagger_1", {"pick": 2, "push": 2, "putdown": 0}, False)
    md, js = write_report(exp, Path(cfg.results))
    data = json.loads(js.read_text())
    assert data["shipped_stage"] == "base" and data["shipped_eval"]["successes"] == 6
    assert data["eval"]["successes"] == 4  # the last stage's
    assert "Shipped by the `ship` step: the base checkpoint, 6/12 (50.0%) above." in md.read_text()


def _dataset(root: Path, tasks: list[int]) -> None:
    """A dataset folder with one frame per episode of the given task indices (data + info.json)."""
    import pandas as pd

    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta").mkdir()
    pd.DataFrame({"episode_index": range(len(tasks)), "sim.task_index": [[t] for t in tasks]}).to_parquet(
        root / "data" / "chunk-000" / "file-000.parquet")
    (root / "meta" / "info.json").write_text(json.dumps({"total_episodes": len(tasks), "total_frames": len(tasks)}))


def test_refresh_leaves_out_the_stale_episodes_of_the_task(tmp_path):
    """--refresh-task putdown --refresh-round 2: the put-down episodes recorded before round 2 are
    left out of round 2's and later rounds' training (the merges append, so their indices stay);
    round 1 trains on everything; the report says what was replaced."""
    for bad, match in [({"refresh_task": "place"}, "--refresh-task must be one of pick, push, putdown"),
                       ({"refresh_task": "putdown", "refresh_round": 3}, "--refresh-round must be a DAgger round, 1..2"),
                       ({"refresh_task": "putdown", "refresh_round": 1, "refresh_episodes": 0}, "--refresh-episodes must be >= 1")]:
        with pytest.raises(ConfigError, match=match):
            CpuScaleConfig(out=str(tmp_path / "run"), dagger_rounds=2, **bad).validate()
    cfg = CpuScaleConfig(out=str(tmp_path / "run"), dagger_rounds=3, refresh_task="putdown", refresh_round=2,
                         results=str(tmp_path / "res"))
    cfg.validate()
    exp = Experiment(cfg)
    data = exp.out / "data"
    _dataset(data / "panda_all", [0, 1, 2, 0, 1, 2])
    _dataset(data / "train_round_1", [0, 1, 2, 0, 1, 2, 2, 0])  # + round 1's DAgger episodes
    _dataset(data / "refresh_2", [2, 2, 2])
    _dataset(data / "train_round_2", [0, 1, 2, 0, 1, 2, 2, 0, 1, 2, 2, 2, 2])  # + DAgger 2 + refresh
    _dataset(data / "train_round_3", [0, 1, 2, 0, 1, 2, 2, 0, 1, 2, 2, 2, 2, 0, 1])
    assert exp.train_episodes(1) is None
    assert exp.stale_episodes() == [2, 5, 6]
    assert exp.train_episodes(2) == [0, 1, 3, 4, 7, 8, 9, 10, 11, 12]
    assert exp.train_episodes(3) == [0, 1, 3, 4, *range(7, 15)]
    cmd = exp.train_cmd(data / "train_round_2_labeled", exp.train_dir("dagger_2"), 10, init=exp.train_dir("dagger_1"),
                        episodes=exp.train_episodes(2))
    assert cmd[-1] == "--dataset.episodes=[0,1,3,4,7,8,9,10,11,12]"
    md, js = write_report(exp, Path(cfg.results))
    assert json.loads(js.read_text())["refresh"] == {"task": "putdown", "round": 2, "stale_episodes_left_out": 3,
                                                     "new_demonstrations": 3}
    assert "Round 2 replaced the 3 putdown episodes recorded before it" in md.read_text()


def test_merge_inputs_of_an_earlier_contract_are_upgraded_first(tmp_path, monkeypatch):
    """Before a merge, a recording of an earlier `record` (here: its action yaw wraps at +-pi) is
    copied into the current contract by `modattn-data upgrade` — the first recording under the step
    `upgrade`, a later one under `dagger_<k>_upgrade_<name>` — and the merge takes the copy; a current
    recording is taken as it is."""
    from modattn_data.contract import ACTION_YAW_RANGE, SIM_DRIVER, SIM_EPISODE_SUCCESS, with_feature_meta
    from modattn_data.record.recorder import ACTION_DEFINITION, WRAPPED_YAW_ACTION_DEFINITION

    exp = Experiment(CpuScaleConfig(out=str(tmp_path / "run"), dagger_rounds=2))
    data = exp.out / "data"
    calls = []
    monkeypatch.setattr(exp, "run", lambda name, cmd, done=None, **kw: calls.append((name, cmd[1:], done)))

    def recording(root: Path, action: str, **extra) -> Path:
        _dataset(root, [0, 1])
        plain = {k: {"dtype": "int64", "shape": [1]} for k in (SIM_DRIVER, SIM_EPISODE_SUCCESS)}
        features = with_feature_meta({"observation.state": {"dtype": "float32", "shape": [8]}, **plain},
                                     recording={"robot": "panda", "action": action, **extra})
        (root / "meta" / "info.json").write_text(json.dumps({"total_episodes": 2, "features": features}))
        return root

    old = recording(data / "train_round_1", WRAPPED_YAW_ACTION_DEFINITION)
    new = recording(data / "dagger_2", ACTION_DEFINITION, **{ACTION_YAW_RANGE: [-1.57, 4.71]})
    first = recording(data / "panda_all", WRAPPED_YAW_ACTION_DEFINITION)
    assert exp.current(new, 2) == new and calls == []
    assert exp.current(old, 2) == data / "train_round_1_upgraded"
    assert exp.current(first, 1) == exp.upgraded
    assert [c[0] for c in calls] == ["dagger_2_upgrade_train_round_1", "upgrade"]
    assert calls[0][1] == ["upgrade", "--root", str(old), "--out", str(data / "train_round_1_upgraded")]
    assert calls[0][2] == data / "train_round_1_upgraded" / "meta" / "info.json"
