"""experiments/recipes.py: every recipe gets the same budget (expert-labelled episodes, training
steps), the DAgger recipe's round is driven by its own first checkpoint and trains on the right
episodes of the merge, and the report reads the evaluations it was asked for and refuses others."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.recipes import RecipesConfig, RecipesRun, markdown  # noqa: E402
from modattn_data.errors import ConfigError  # noqa: E402


def _dry(tmp_path, **kw) -> RecipesRun:
    run = RecipesRun(RecipesConfig(out=str(tmp_path / "run"), dry_run=True, **kw))
    run.execute()
    return run


def _option(cmd: str, name: str) -> str:
    m = re.search(rf"--{re.escape(name)}[= ](\S+)", cmd)
    assert m, f"no --{name} in {cmd}"
    return m.group(1)


def test_every_recipe_gets_the_same_budget(tmp_path):
    run = _dry(tmp_path, episodes=20, steps=30, dagger_episodes=8, dagger_steps=10)
    records = [c for c in run.commands if " record " in c and "heldout" not in c]
    assert [(_option(c, "noise") if "--noise" in c else "policy") for c in records] == ["none", "dart", "policy"]
    assert [_option(c, "episodes") for c in records] == ["20", "20", "8"]
    train = {_option(c, "job_name"): c for c in run.commands if "lerobot-train" in c}
    assert list(train) == ["recipes_reactive", "recipes_dart", "recipes_dart_dagger_1", "recipes_dart_dagger"]
    steps = {k: int(_option(c, "steps")) for k, c in train.items()}
    assert steps["recipes_reactive"] == steps["recipes_dart"] == 30
    assert steps["recipes_dart_dagger_1"] + steps["recipes_dart_dagger"] == 30
    # the DAgger recipe: its first 12 DART demonstrations, then those and the 8 DAgger episodes of the merge
    first = train["recipes_dart_dagger_1"]
    assert "dart_labeled" in first and _option(first, "dataset.episodes") == "[" + ",".join(map(str, range(12))) + "]"
    second = train["recipes_dart_dagger"]
    eps = json.loads(_option(second, "dataset.episodes"))
    assert eps == list(range(12)) + list(range(20, 28)) and len(eps) == 20  # 20 expert-labelled episodes in all
    assert "dart_dagger_labeled" in second and "dart_dagger_1/checkpoints/last/pretrained_model" in _option(second, "policy.path")
    assert "--policy.type=modattn" not in second and "--policy.type=modattn" in first
    dagger = records[2]
    assert _option(dagger, "policy").endswith("dart_dagger_1/checkpoints/last/pretrained_model")
    assert _option(dagger, "beta") == "0.3" and "--noise" not in dagger
    merge = next(c for c in run.commands if "--operation.type=merge" in c)
    assert merge.index("data/dart,") < merge.index("data/dagger]")  # DART first: its episodes keep their indices
    # the order of a recipe's commands: its first training before the round it drives, the merge before the last
    order = [run.commands.index(c) for c in (first, dagger, merge, second)]
    assert order == sorted(order)
    evals = [c for c in run.commands if " eval --policy" in c]
    assert len(evals) == 3 and all("--n-action-steps 1" in c and "--seed 0 " in c for c in evals)
    assert len([c for c in run.commands if "module_errors" in c]) == 3


def test_one_recipe_records_only_what_it_needs(tmp_path):
    run = _dry(tmp_path, recipes=["dart_dagger"], step="record")
    assert len(run.commands) == 1 and "--noise dart" in run.commands[0]
    run = _dry(tmp_path, recipes=["reactive"], step="train")
    assert len(run.commands) == 1 and "reactive_labeled" in run.commands[0]


def test_the_wide_view_recipe_records_plays_and_holds_out_with_the_wide_camera(tmp_path):
    assert "dart_wide" not in RecipesConfig().recipes  # only when asked
    run = _dry(tmp_path, recipes=["dart", "dart_wide"], episodes=20, steps=30, dagger_episodes=8, dagger_steps=10)
    wide = [c for c in run.commands if "dart_wide" in c or "heldout_wide" in c]
    framed = [c for c in run.commands if c not in wide]
    kinds = [" record ", " label ", "lerobot-train", " eval ", "module_errors"]
    assert all(any(k in c for c in wide) for k in kinds)
    assert any(" record " in c and "data/heldout_wide " in c for c in wide)
    # the view is an option of the scene (recordings, evaluation), not of labelling or training
    for c in wide:
        assert ("--camera-view wide" in c) == (" record " in c or " eval " in c), c
    assert not any("--camera-view" in c for c in framed)
    # the same budget and episodes as dart's
    train = {_option(c, "job_name"): c for c in run.commands if "lerobot-train" in c}
    assert _option(train["recipes_dart_wide"], "steps") == _option(train["recipes_dart"], "steps") == "30"
    records = {_option(c, "root"): c for c in run.commands if " record " in c}
    assert {_option(c, "seed") for c in records.values() if "heldout" not in c} == {"0"}
    assert {_option(c, "seed") for c in records.values() if "heldout" in c} == {"1"}
    # each policy's held-out errors on the recording of its own view
    errors = {_option(c, "json").rsplit("/", 1)[-1]: _option(c, "root") for c in run.commands if "module_errors" in c}
    assert errors["dart.json"].endswith("data/heldout_labeled") and errors["dart_wide.json"].endswith("data/heldout_wide_labeled")


@pytest.mark.parametrize("kw, match", [
    ({"recipes": ["old_experts"]}, "--recipes"),
    ({"dagger_episodes": 200}, "--dagger-episodes"),
    ({"dagger_steps": 3000}, "--dagger-steps"),
    ({"dagger_beta": 1.5}, "--dagger-beta"),
    ({"step": "ship"}, "--step"),
])
def test_bad_options_are_refused(tmp_path, kw, match):
    with pytest.raises(ConfigError, match=match):
        RecipesRun(RecipesConfig(out=str(tmp_path), **kw))


def _results(wins: dict, seed: int = 0, per_task: int = 2) -> dict:
    eps, tasks = [], {}
    for t in ("pick", "push", "putdown"):
        won = wins[t]
        eps += [{"task": t, "seed": 0, "success": i < won, "TAR3D_cm": 1.0 + i} for i in range(per_task)]
        tasks[t] = {"episodes": per_task, "successes": won, "success_rate": won / per_task, "success_ci95": [0.0, 1.0],
                    "failures": {"grasp_failed": per_task - won}}
    n = sum(wins.values())
    summary = {"seed": seed, "episodes_per_task": per_task, "instructions": "eval", "tasks": tasks,
               "episodes": 3 * per_task, "successes": n, "success_rate": n / (3 * per_task), "success_ci95": [0.1, 0.9],
               "TAR3D_cm": 1.5, "EE3D_cm": 0.2, "DISP_cm": 0.8}
    for i, e in enumerate(eps):
        e["seed"] = i
    return {"summary": summary, "episodes": eps}


def test_the_report_compares_the_recipes_episode_by_episode(tmp_path):
    cfg = RecipesConfig(out=str(tmp_path / "run"), results=str(tmp_path / "results"), eval_episodes_per_task=2,
                        step="report", recipes=["reactive", "dart"])
    run = RecipesRun(cfg)
    with pytest.raises(ConfigError, match="no evaluation"):
        run.execute()
    for r, wins in (("reactive", {"pick": 1, "push": 0, "putdown": 0}), ("dart", {"pick": 2, "push": 1, "putdown": 0})):
        run.eval_dir(r).mkdir(parents=True)
        (run.eval_dir(r) / "results.json").write_text(json.dumps(_results(wins)))
    written = run.execute()
    result = json.loads((tmp_path / "results" / "recipes.json").read_text())
    assert [p.name for p in written] == ["recipes.json", "recipes.md"]
    assert result["recipes"]["dart"]["all"]["successes"] == 3 and result["recipes"]["reactive"]["pick"]["successes"] == 1
    assert result["paired"]["dart vs reactive"] == {"only_first": 2, "only_second": 0, "both": 1, "neither": 3}
    assert any("heldout" in m for m in result["missing"])
    md = (tmp_path / "results" / "recipes.md").read_text()
    assert "| reactive expert + DART noise (`dart`) |" in md and "grasp_failed 3" in md
    assert markdown(result) == md
    # an evaluation of other episodes is refused, not compared
    (run.eval_dir("dart") / "results.json").write_text(json.dumps(_results({"pick": 2, "push": 1, "putdown": 0}, seed=5)))
    with pytest.raises(ConfigError, match="another evaluation"):
        run.execute()


def test_the_dagger_round_is_summarised_from_its_frames(tmp_path):
    import pandas as pd

    from experiments.recipes import dagger_round
    from modattn_data.contract import DRIVER_EXPERT, DRIVER_POLICY, SIM_DRIVER, SIM_EPISODE_SUCCESS

    assert dagger_round(tmp_path / "none") is None
    (tmp_path / "data" / "chunk-000").mkdir(parents=True)
    pd.DataFrame({"episode_index": [0, 0, 0, 1, 1], SIM_EPISODE_SUCCESS: [1, 1, 1, 0, 0],
                  SIM_DRIVER: [DRIVER_POLICY, DRIVER_EXPERT, DRIVER_POLICY, DRIVER_POLICY, DRIVER_EXPERT]}
                 ).to_parquet(tmp_path / "data" / "chunk-000" / "file-000.parquet")
    assert dagger_round(tmp_path) == {"episodes": 2, "frames": 5, "done": 1, "policy_steps": 0.6}


def test_a_dart_recording_of_another_size_is_refused_before_the_merge_indices_go_wrong(tmp_path):
    run = RecipesRun(RecipesConfig(out=str(tmp_path / "run"), recipes=["dart_dagger"], step="train"))
    (run.data["dart"] / "meta").mkdir(parents=True)
    (run.data["dart"] / "meta" / "info.json").write_text(json.dumps({"total_episodes": 150, "total_frames": 9}))
    with pytest.raises(ConfigError, match="--episodes 150"):
        run.execute()
