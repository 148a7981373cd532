"""The language tests of `modattn-data eval`: --instructions-file, --synonyms, experiments/language.py."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import sys
from pathlib import Path

import pytest
from test_eval import checkpoint  # noqa: F401  (the tiny trained policy)

from modattn_data.cli import main as modattn_data
from modattn_data.errors import ConfigError, DatasetError

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "experiments" / "data"
TASKS = ("pick", "push", "putdown")


def _write(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def captured_tasks(monkeypatch):
    """The `task` strings of every batch the policy's preprocessor receives during `evaluate`."""
    from modattn_data.eval import closed_loop

    seen: list[str] = []
    load = closed_loop.load_policy

    def load_and_watch(*args, **kwargs):
        policy, pre, post = load(*args, **kwargs)

        def watched(batch):
            seen.extend(batch["task"])
            return pre(batch)

        return policy, watched, post

    monkeypatch.setattr(closed_loop, "load_policy", load_and_watch)
    return seen


def _in_order(seen: list[str]) -> list[str]:
    """The sequence of distinct consecutive strings (one per episode: a policy is queried every step)."""
    return [s for i, s in enumerate(seen) if i == 0 or seen[i - 1] != s]


# -- the files ----------------------------------------------------------------------------------

def test_shipped_files_parse():
    from modattn_data.eval.language import read_instructions_file, read_synonyms_file
    from modattn_data.sim.objects import OBJECT_NAMES

    lines = read_instructions_file(str(DATA / "free_form_instructions.tsv"))
    assert len(lines) == 30 and all(sum(x.task == t for x in lines) == 10 for t in TASKS)
    assert {x.target for x in lines} == set(OBJECT_NAMES)
    assert len({x.sentence for x in lines}) == 30
    syn = read_synonyms_file(str(DATA / "object_synonyms.tsv"))
    assert set(syn) == set(OBJECT_NAMES) and all(2 <= len(v) <= 3 for v in syn.values())
    assert "red block" in syn["cube"]


def test_instructions_file_errors(tmp_path):
    from modattn_data.errors import ConfigError
    from modattn_data.eval.language import read_instructions_file

    ok = ["# a comment", "", "pick\tcube\tLift the red block.", "push\tCoke can (red)\tShove the coke.",
          "putdown\tpepsi can\tSet it down."]
    lines = read_instructions_file(str(_write(tmp_path / "ok.tsv", ok)))
    assert [(x.task, x.target, x.line) for x in lines] == [("pick", "cube", 3), ("push", "coke", 4), ("putdown", "pepsi", 5)]
    assert lines[0].sentence == "Lift the red block."

    cases = {
        "bad task": (["pick\tcube\tfine", "stack\tcube\tStack it."], r"line 2: unknown task 'stack'; valid tasks: pick, push, putdown"),
        "unknown object": (["pick\tbanana\tGrab the banana."], r"line 1: unknown object 'banana'; valid objects: cube \(red cube\), coke"),
        "columns": (["pick\tcube\tok", "", "pick cube no tabs"], r"line 3: expected 3 tab-separated columns .* got 1 tab-separated"),
        "four columns": (["pick\tcube\tone\ttwo"], r"line 1: expected 3 .* got 4 tab-separated"),
        "empty column": (["pick\t\tLift it."], r"line 1: .* got an empty column"),
        "empty": (["# only a comment"], r"has no instruction lines"),
    }
    for name, (text, message) in cases.items():
        with pytest.raises(ConfigError, match=message):
            read_instructions_file(str(_write(tmp_path / f"{name}.tsv", text)))
    with pytest.raises(ConfigError, match=r"--instructions-file .*missing.tsv: no such file"):
        read_instructions_file(str(tmp_path / "missing.tsv"))


def test_synonyms_file_errors_and_warning(tmp_path, caplog):
    from modattn_data.errors import ConfigError
    from modattn_data.eval.language import read_synonyms_file

    with caplog.at_level(logging.WARNING, logger="modattn_data.eval.language"):
        syn = read_synonyms_file(str(_write(tmp_path / "s.tsv", ["cube\tred block", "red cube\tscarlet box",
                                                                     "cube\tred block", "coke\tcola"])))
    assert syn["cube"] == ("red block", "scarlet box") and syn["coke"] == ("cola",) and syn["milk"] == ()
    assert "no synonym for pepsi, milk, bottle, bread" in caplog.text
    with pytest.raises(ConfigError, match=r"--synonyms .* line 2: unknown object 'banana'; valid objects: cube"):
        read_synonyms_file(str(_write(tmp_path / "bad.tsv", ["cube\tblock", "banana\tyellow thing"])))
    with pytest.raises(ConfigError, match=r"line 1: expected 2 tab-separated columns"):
        read_synonyms_file(str(_write(tmp_path / "cols.tsv", ["cube\tblock\tbrick"])))
    with pytest.raises(ConfigError, match="no such file"):
        read_synonyms_file(str(tmp_path / "nope.tsv"))


def test_synonyms_replace_the_template_phrase_only():
    from modattn_data.eval.rollout import draw_eval_episode
    from modattn_data.sim.instructions import noun_phrase, phrasings

    syn = {"cube": ("red block",), "coke": ("cola tin",), "pepsi": ("blue soda",), "milk": ("milk pack",),
           "bottle": ("green flask",), "bread": ("loaf",)}
    for i in range(12):
        plain = draw_eval_episode(3, i, TASKS, "eval")
        with_syn = draw_eval_episode(3, i, TASKS, "eval", syn)
        assert (with_syn.task, with_syn.target, with_syn.layout_seed) == (plain.task, plain.target, plain.layout_seed)
        assert with_syn.synonym == syn[plain.target][0] and plain.synonym is None
        # the sentence is the same but for the template's "<adjective> <noun>" phrase
        phrases = sorted({noun_phrase(p) for p in phrasings(plain.task, plain.target)}, key=len, reverse=True)
        low = plain.instruction.lower()
        used = next(p for p in phrases if f" {p}" in low)
        assert with_syn.instruction.lower() == low.replace(f" {used}", f" {with_syn.synonym}", 1)
    # an object without synonyms keeps its phrase
    assert draw_eval_episode(3, 0, TASKS, "eval", {}).instruction == draw_eval_episode(3, 0, TASKS, "eval").instruction


def test_rename_object_matches_the_generator():
    import numpy as np
    import torch

    from modattn_data.eval.module_errors import synonym_renamer
    from modattn_data.sim.instructions import phrasings_in_split, rename_object, render

    for seed in range(60):
        task, target = TASKS[seed % 3], ("cube", "coke", "pepsi", "milk", "bottle", "bread")[seed % 6]
        options = phrasings_in_split(task, target, "all")
        p = options[seed % len(options)]
        plain = render(p, np.random.default_rng(seed))
        assert rename_object(plain, target, "Cola Tin") == render(p, np.random.default_rng(seed), object_phrase="Cola Tin")
    assert rename_object("PICK UP THE GREEN GLASS BOTTLE!", "bottle", "green flask") == "PICK UP THE GREEN FLASK!"
    with pytest.raises(ValueError, match="none of its template phrases"):
        rename_object("Lift the thing.", "cube", "red block")
    names = ["cube", "bread"]
    rename = synonym_renamer({"cube": ("red block", "scarlet box"), "bread": ()}, names)
    got = rename(["pick up the red cube", "push the bread", "pick up the red cube", "move it"],
                 torch.tensor([0, 0, 1, 2]), torch.tensor([0, 1, 0, -1]))
    assert got == ["pick up the red block", "push the bread", "pick up the scarlet box", "move it"]
    with pytest.raises(DatasetError, match="episode 3: .*templates"):
        rename(["Lift the thing."], torch.tensor([3]), torch.tensor([0]))


@pytest.mark.slow
def test_module_errors_name_the_target_by_a_synonym(checkpoint, tmp_path, captured_tasks):  # noqa: F811
    from modattn_data.eval.language import read_synonyms_file
    from modattn_data.eval.module_errors import main as module_errors
    from modattn_data.sim.instructions import rename_object

    lab = checkpoint.parents[3] / "lab"  # the fixture's labelled recording: one pick episode
    f = DATA / "object_synonyms.tsv"
    base = ["--policy", str(checkpoint), "--root", str(lab), "--repo-id", "local/lab", "--episodes", "0"]
    assert module_errors([*base, "--json", str(tmp_path / "plain.json")]) == 0
    plain = list(captured_tasks)
    assert module_errors([*base, "--synonyms", str(f), "--json", str(tmp_path / "syn.json")]) == 0
    renamed = captured_tasks[len(plain):]
    res = json.loads((tmp_path / "syn.json").read_text())
    (target,) = res["per_target"]
    first = read_synonyms_file(str(f))[target][0]  # episode 0: the target's first synonym
    assert len(set(plain)) == 1 and renamed == [rename_object(plain[0], target, first)] * len(plain)
    assert renamed[0] != plain[0]
    assert res["synonyms"]["sha256"] == hashlib.sha256(f.read_bytes()).hexdigest() and res["synonyms"]["entries"] == 18
    assert res["frames"] == json.loads((tmp_path / "plain.json").read_text())["frames"]


def test_eval_refuses_options_that_clash_with_the_file(tmp_path, capsys):
    (tmp_path / "config.json").write_text("{}")
    f = _write(tmp_path / "i.tsv", ["pick\tcube\tLift the red block."])
    base = ["eval", "--policy", str(tmp_path), "--instructions-file", str(f)]
    for extra, named in ((["--episodes", "3"], "--episodes"), (["--task", "pick"], "--task"),
                         (["--episodes-per-task", "2"], "--episodes-per-task"), (["--synonyms", str(f)], "--synonyms")):
        assert modattn_data([*base, *extra]) == 2
        err = capsys.readouterr().err
        assert "--instructions-file decides the episodes" in err and f"leave {named} out" in err
    assert modattn_data(["eval", "--policy", str(tmp_path), "--instructions-file-repeats", "2"]) == 2
    assert "--instructions-file-repeats needs --instructions-file" in capsys.readouterr().err
    assert modattn_data(["eval", "--policy", str(tmp_path), "--instructions-file", str(tmp_path / "no.tsv")]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = _write(tmp_path / "bad.tsv", ["pick\tcube\tok", "pick\tufo\tGrab the UFO."])
    assert modattn_data(["eval", "--policy", str(tmp_path), "--instructions-file", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "line 2: unknown object 'ufo'" in err and "bread (loaf of bread" in err


def test_episode_counts_with_a_file(tmp_path):
    from modattn_data.eval.closed_loop import EvalConfig

    (tmp_path / "config.json").write_text("{}")
    f = _write(tmp_path / "i.tsv", ["pick\tcube\tA.", "push\tmilk\tB.", "putdown\tbread\tC."])
    cfg = EvalConfig(policy=str(tmp_path), instructions_file=str(f), instructions_file_repeats=2)
    cfg.validate()
    episodes = cfg.plan()
    assert cfg.n_episodes == 6 and [e.instruction for e in episodes] == ["A.", "B.", "C."] * 2
    assert len({e.layout_seed for e in episodes}) == 6  # each pass in new layouts


# -- closed loop with the tiny checkpoint -------------------------------------------------------------

def test_eval_plays_the_instructions_file_in_order(checkpoint, tmp_path, captured_tasks, capsys):  # noqa: F811
    from modattn_data.eval.rollout import draw_eval_episode

    sentences = ["Put the white box down, please.", "grab the little red block", "Shove | the Pepsi can!"]
    f = _write(tmp_path / "mine.tsv", ["# mine", f"putdown\tmilk\t{sentences[0]}", "",
                                       f"pick\tred cube\t{sentences[1]}", f"push\tPepsi can (blue)\t{sentences[2]}"])
    out = tmp_path / "ev"
    assert modattn_data(["eval", "--policy", str(checkpoint), "--instructions-file", str(f), "--max-steps", "2",
                         "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "instructions:" in printed and "3 sentences" in printed
    assert _in_order(captured_tasks) == sentences and len(captured_tasks) == 6  # 2 steps an episode, unchanged text
    res = json.loads((out / "results.json").read_text())
    eps = res["episodes"]
    assert [(e["task"], e["target"], e["instruction"], e["line"]) for e in eps] == [
        ("putdown", "milk", sentences[0], 2), ("pick", "cube", sentences[1], 4), ("push", "pepsi", sentences[2], 5)]
    assert [e["seed"] for e in eps] == [draw_eval_episode(0, i, TASKS, "eval").layout_seed for i in range(3)]
    s = res["summary"]
    assert s["episodes"] == 3 and s["episodes_per_task"] is None and s["instructions"] is None
    assert s["instructions_file"] == {"path": str(f.resolve()), "sha256": hashlib.sha256(f.read_bytes()).hexdigest(),
                                      "entries": 3, "repeats": 1}
    rows = s["per_instruction"]
    assert [r["instruction"] for r in rows] == sentences and [r["lines"] for r in rows] == [[2], [4], [5]]
    assert all(r["episodes"] == 1 and 0 <= r["success_ci95"][0] <= r["success_ci95"][1] <= 1 for r in rows)
    md = (out / "results.md").read_text()
    assert f"instructions from {f.resolve()}" in md and s["instructions_file"]["sha256"] in md
    assert "| 4 | pick | cube | grab the little red block | 1 |" in md and "Shove \\| the Pepsi can!" in md


def test_eval_synonyms_reach_the_policy(checkpoint, tmp_path, captured_tasks):  # noqa: F811
    from modattn_data.eval.language import read_synonyms_file
    from modattn_data.eval.rollout import draw_eval_episode

    out = tmp_path / "syn"
    f = DATA / "object_synonyms.tsv"
    assert modattn_data(["eval", "--policy", str(checkpoint), "--episodes", "2", "--max-steps", "2",
                         "--synonyms", str(f), "--out", str(out), "--quiet"]) == 0
    syn = read_synonyms_file(str(f))
    expected = [draw_eval_episode(0, i, TASKS, "eval", syn) for i in range(2)]
    plain = [draw_eval_episode(0, i, TASKS, "eval") for i in range(2)]
    assert _in_order(captured_tasks) == [e.instruction for e in expected]
    for e, p in zip(expected, plain, strict=True):
        assert e.synonym in syn[e.target] and e.synonym.lower() in e.instruction.lower() and e.instruction != p.instruction
    res = json.loads((out / "results.json").read_text())
    assert [ep["synonym"] for ep in res["episodes"]] == [e.synonym for e in expected]
    s = res["summary"]
    assert s["synonyms"]["sha256"] == hashlib.sha256(f.read_bytes()).hexdigest() and s["synonyms"]["entries"] == 18
    assert s["synonyms"]["objects"]["cube"] == list(syn["cube"]) and "per_instruction" not in s
    assert "Synonyms file:" in (out / "results.md").read_text()


# -- experiments/language.py ----------------------------------------------------------------------------

def _language_module():
    spec = importlib.util.spec_from_file_location("language_experiment", ROOT / "experiments" / "language.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_language_experiment_commands(tmp_path, capsys):
    lang = _language_module()
    assert lang.main(["--policy", "ckpt", "--out", str(tmp_path), "--episodes-per-task", "1", "--max-steps", "3",
                      "--dry-run"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert [p.split(":")[0] for p in printed] == ["templates", "free_form", "synonyms"]
    for p in printed:
        assert " eval --policy ckpt --robot panda --seed 0" in p and "--max-steps 3" in p and "--workers 2 --resume" in p
    templates, free_form, synonyms = printed
    assert "--episodes-per-task 1 --instructions eval" in templates and "--synonyms" not in templates
    assert f"--instructions-file {DATA / 'free_form_instructions.tsv'} --instructions-file-repeats 1" in free_form
    assert "--episodes-per-task" not in free_form
    assert f"--synonyms {DATA / 'object_synonyms.tsv'}" in synonyms and f"--out {tmp_path / 'synonyms'}" in synonyms
    cfg = lang.LanguageConfig(policy="ckpt", scale="paper")
    cmds = lang.commands(cfg, tmp_path)
    assert "30" == cmds["templates"][cmds["templates"].index("--episodes-per-task") + 1]
    assert "3" == cmds["free_form"][cmds["free_form"].index("--instructions-file-repeats") + 1]


def test_language_experiment_refuses_bad_options(capsys):
    from modattn_data.cli import run_command

    lang = _language_module()
    assert run_command("language", lang.main, ["--policy", "ckpt", "--scale", "gpu"]) == 2
    assert "--scale must be one of cpu, paper" in capsys.readouterr().err
    assert run_command("language", lang.main, ["--dry-run"]) == 2
    assert "--policy is required" in capsys.readouterr().err


def test_language_experiment_pairs_synonyms_with_templates():
    from experiments.common import sign_test

    lang = _language_module()

    def ep(i, task, won, tar, lang_acc=1.0, failure=None):
        return {"index": i, "seed": 100 + i, "task": task, "target": "cube", "success": won, "TAR3D_cm": tar,
                "LANG_acc": lang_acc, "failure": None if won else failure or "grasp_failed"}

    templates = [ep(0, "pick", True, 1.0), ep(1, "pick", True, 2.0), ep(2, "push", False, 4.0), ep(3, "push", True, 1.0)]
    synonyms = [ep(0, "pick", False, 5.0, failure="wrong_object"), ep(1, "pick", True, 2.0),
                ep(2, "push", True, 3.0), ep(3, "push", False, 9.0, lang_acc=0.5)]
    t = lang.paired_synonyms(templates, synonyms)
    assert t["all"] == {"only_first": 2, "only_second": 1, "both": 1, "neither": 0, "sign_test_p": 1.0}
    assert t["pick"]["only_first"] == 1 and t["push"]["only_second"] == 1 and "putdown" not in t
    lost = t["lost_with_synonym"]
    assert lost["episodes"] == 2 and lost["TAR3D_cm_templates"] == 1.0 and lost["TAR3D_cm_synonyms"] == 7.0
    assert lost["LANG_every_step"] == 1 and lost["failures"] == {"grasp_failed": 1, "wrong_object": 1}
    with pytest.raises(ConfigError, match="same --seed"):
        lang.paired_synonyms(templates, [{**synonyms[0], "target": "bread"}, *synonyms[1:]])
    # exact two-sided sign test: 0 of 5 discordant pairs one way is 2 / 32; 4 against 15 is p = 0.0192
    assert sign_test(0, 0) == 1.0 and sign_test(5, 0) == pytest.approx(2 / 32) and sign_test(3, 3) == 1.0
    assert sign_test(15, 4) == pytest.approx(0.019211, abs=1e-6)


@pytest.mark.slow
def test_language_experiment_tiny_run(checkpoint, tmp_path):  # noqa: F811
    lang = _language_module()
    f = _write(tmp_path / "two.tsv", ["pick\tcube\tLift the red block.", "push\tbread\tPush the loaf."])
    results = tmp_path / "results"
    assert lang.main(["--policy", str(checkpoint), "--out", str(tmp_path / "run"), "--episodes-per-task", "1",
                      "--max-steps", "2", "--instructions-file", str(f), "--results", str(results)]) == 0
    data = json.loads((results / "language.json").read_text())
    conds = data["conditions"]
    assert list(conds) == ["templates", "free_form", "synonyms"]
    assert [conds[c]["episodes"] for c in conds] == [3, 2, 3]
    assert [r["instruction"] for r in conds["free_form"]["per_instruction"]] == ["Lift the red block.", "Push the loaf."]
    md = (results / "language.md").read_text()
    assert "| free_form |" in md and "| 1 | pick | cube | Lift the red block. |" in md and "sha256" in md
    pair = data["templates_vs_synonyms"]["all"]
    assert sum(pair[k] for k in ("both", "only_first", "only_second", "neither")) == 3
    assert "## Templates against synonyms, episode by episode" in md and "| all |" in md
    assert data["machine"] and "--synonyms" in conds["synonyms"]["command"]
    assert all(0.0 < conds[c]["LANG_p"] <= 1.0 for c in conds)  # LANG's probability of the target, from eval
    assert f"| {conds['free_form']['LANG_p']:.4f} |" in md


# -- training-time name augmentation -----------------------------------------------------------------

def _words(text: str) -> set[str]:
    import re

    return set(re.findall(r"\w+", text.lower()))


def test_training_names_leave_the_test_synonyms_unseen():
    """experiments/data/object_names_train.tsv lists every template phrase of each object (what is
    found and swapped) and new names none of whose words outside the templates' is in the synonym
    test or the free-form sentences."""
    from modattn_data.eval.language import read_instructions_file, read_synonyms_file
    from modattn_data.sim.instructions import NOUN_PHRASES, Phrasing, noun_phrase
    from modattn_train.instruction_augment import read_names_file

    groups = read_names_file(str(DATA / "object_names_train.tsv"))
    assert set(groups) == set(NOUN_PHRASES)
    templates = set()
    for obj, (adjs, nouns) in NOUN_PHRASES.items():
        own = {noun_phrase(Phrasing("", a, n)) for a in adjs for n in nouns}
        assert own <= set(groups[obj]), obj
        templates |= own
    template_words = set().union(*map(_words, templates))
    new = [n for names in groups.values() for n in names if n not in templates]
    assert len(new) >= 4 * len(groups)
    new_words = set().union(*map(_words, new)) - template_words
    synonyms = read_synonyms_file(str(DATA / "object_synonyms.tsv"))
    test_words = set().union(*(_words(s) for syns in synonyms.values() for s in syns))
    free_words = set().union(*(_words(line.sentence) for line in
                               read_instructions_file(str(DATA / "free_form_instructions.tsv"))))
    assert new_words and not new_words & test_words and not new_words & free_words
    assert not {s.lower() for syns in synonyms.values() for s in syns} & {n.lower() for n in new}


def test_name_swap_keeps_the_object_and_the_casing(tmp_path):
    from modattn_train.instruction_augment import NameSwap, read_names_file

    swap = NameSwap({"coke": ["red can", "cherry can"], "pepsi": ["pepsi coke can", "navy can"],
                     "bottle": ["bottle", "green vessel"]}, prob=0.5)
    assert swap.swap("Pick up the red can!", 0.1, 0.0) == "Pick up the cherry can!"
    assert swap.swap("PICK UP THE RED CAN!", 0.1, 0.0) == "PICK UP THE CHERRY CAN!"
    assert swap.swap("push the pepsi coke can", 0.1, 0.9) == "push the navy can"  # the longest name wins
    assert swap.swap("Pick up the red can!", 0.7, 0.0) == "Pick up the red can!"  # draw >= prob: kept
    assert swap.swap("grab the bottles", 0.0, 0.0) == "grab the bottles"  # whole words only
    assert swap.swap("lift the milk", 0.0, 0.0) == "lift the milk"  # no listed object
    import torch

    torch.manual_seed(0)
    always = NameSwap({"coke": ["red can", "cherry can"]}, prob=1.0)
    assert always(["pick the red can", "pick the cherry can", "push it"]) == [
        "pick the cherry can", "pick the red can", "push it"]
    for one in (["red can"], ["red can", "Red Can"]):
        with pytest.raises(ConfigError, match="fewer than two names"):
            NameSwap({"coke": one}, prob=0.5)
    with pytest.raises(ConfigError, match="names both coke and pepsi"):
        read_names_file(str(_write(tmp_path / "twice.tsv", ["coke\tred can", "coke\tcan", "pepsi\tcan", "pepsi\tnavy can"])))
    with pytest.raises(ConfigError, match="expected 2 tab-separated columns object<TAB>name"):
        read_names_file(str(_write(tmp_path / "bad.tsv", ["coke red can"])))
    with pytest.raises(ConfigError, match="augment_names_prob"):
        NameSwap({"coke": ["red can", "cherry can"]}, prob=1.5)


def test_the_name_augmentation_experiment_pairs_names_with_plain(tmp_path):
    sys.path.insert(0, str(ROOT))
    from experiments.language import CONDITIONS
    from experiments.common import sign_test
    from experiments.name_augmentation import NamesConfig, NamesRun, _p

    base = tmp_path / "base"
    base.mkdir()
    (base / "config.json").write_text("{}")
    cfg = NamesConfig(out=str(tmp_path / "run"), results=str(tmp_path / "results"), base=str(base), dry_run=True,
                      eval_seeds=[0, 1])
    run = NamesRun(cfg)
    run.execute()
    train = [c for c in run.commands if "lerobot-train" in c]
    assert len(train) == 2 and all(f"--policy.path={base}" in c and "mix_labeled" in c for c in train)
    assert ["--policy.augment_names_file=" in c for c in train] == [False, True]
    assert f"--policy.augment_names_file={DATA / 'object_names_train.tsv'}" in train[1]
    # the same data and options but for the output folder
    assert train[0].replace("train/plain", "train/names").split(" --job_name")[0] == train[1].split(" --job_name")[0]
    dagger = [c for c in run.commands if " record " in c and "--policy " in c]
    assert len(dagger) == 1 and f"--policy {base}" in dagger[0] and "--task all" in dagger[0]
    language = [c for c in run.commands if "language.py" in c]
    assert len(language) == 4 and all("--scale paper" in c for c in language)
    errors = [c for c in run.commands if "modattn_data.eval.module_errors" in c]
    assert len(errors) == 4 and sum("--synonyms" in c for c in errors) == 2
    with pytest.raises(ConfigError, match="variants"):
        NamesRun(NamesConfig(out=str(tmp_path / "x"), base=str(base), variants=["nope"]))
    with pytest.raises(ConfigError, match="names-file"):
        NamesRun(NamesConfig(out=str(tmp_path / "x"), base=str(base), names_file=str(tmp_path / "none.tsv")))

    # the report from two policies' language runs: names wins episodes 0 and 1 alone, plain episode 2
    cfg.dry_run, cfg.eval_seeds = False, [0]
    run = NamesRun(cfg)
    for v, wins in (("plain", {2, 3}), ("names", {0, 1, 3})):
        out = run.language_dir(v, 0)
        group = {"episodes": 4, "successes": len(wins), "success_rate": len(wins) / 4, "success_ci95": [0.1, 0.9],
                 "LANG_acc": 1.0, "TAR3D_cm": 1.5, "tasks": {"pick": {"episodes": 4, "successes": len(wins)}}}
        pair = {"all": {"only_first": 1, "only_second": 0, "both": 1, "neither": 2, "sign_test_p": 1.0}}
        out.mkdir(parents=True)
        (out / "language.json").write_text(json.dumps({"conditions": {c: group for c in CONDITIONS},
                                                       "templates_vs_synonyms": pair}))
        for c in CONDITIONS:
            (out / c).mkdir()
            eps = [{"index": i, "seed": 100 + i, "success": i in wins, "task": "pick", "target": "cube",
                    "TAR3D_cm": [1.0, 2.0, 30.0, None][i]} for i in range(4)]
            (out / c / "results.json").write_text(json.dumps({"episodes": eps[::-1]}))
    md, js = run.report()
    data = json.loads(js.read_text())
    assert data["against_plain"]["names"]["synonyms"]["seed0"] == {"only_first": 1, "only_second": 2, "both": 1,
                                                                   "neither": 0, "sign_test_p": 1.0}
    assert data["against_plain"]["names"]["templates"]["pooled"]["only_second"] == 2
    assert data["language"]["names_seed0"]["conditions"]["synonyms"]["TAR3D_cm_median"] == 2.0  # of 1, 2 and 30
    assert set(data["missing"]) == {f"heldout_module_errors_{v}{s}" for v in ("plain", "names") for s in ("", "_synonyms")}
    text = md.read_text()
    assert "| names | synonyms | seed0 | 1 | 1 | 2 | 0 | 1.000 |" in text and "Not run yet" in text
    frozen = NamesRun(NamesConfig(out=str(tmp_path / "f"), base=str(base), dry_run=True, variants=["names_lang_frozen"]))
    frozen.execute()
    train = [c for c in frozen.commands if "lerobot-train" in c]
    assert len(train) == 1 and '--policy.freeze_modules=["LANG","LANGUAGE"]' in train[0] and "augment_names_file" in train[0]
    slots = NamesRun(NamesConfig(out=str(tmp_path / "s"), base=str(base), dry_run=True, variants=["names_class_tar"]))
    slots.execute()
    train = [c for c in slots.commands if "lerobot-train" in c]
    assert len(train) == 1 and '--policy.class_readers=["TAR2D","TAR3D"]' in train[0] and '["LANG","LANGUAGE"]' in train[0]
    assert "class_readers_see_language" not in train[0]
    blind = NamesRun(NamesConfig(out=str(tmp_path / "b"), base=str(base), dry_run=True, variants=["names_class_tar_blind"]))
    blind.execute()
    train = [c for c in blind.commands if "lerobot-train" in c]
    assert len(train) == 1 and '--policy.class_readers=["TAR2D","TAR3D"]' in train[0] and '["LANG","LANGUAGE"]' in train[0]
    assert train[0].endswith("--policy.class_readers_see_language=false")

    # names_class_tar is also paired with names_lang_frozen, the run one option away
    cfg.variants = ["plain", "names_lang_frozen", "names_class_tar"]
    run = NamesRun(cfg)
    for v, wins in (("names_lang_frozen", {0}), ("names_class_tar", {1, 2})):
        out = run.language_dir(v, 0)
        out.mkdir(parents=True)
        (out / "language.json").write_text(run.language_dir("plain", 0).joinpath("language.json").read_text())
        for c in CONDITIONS:
            (out / c).mkdir()
            eps = [{"index": i, "seed": 100 + i, "success": i in wins, "task": "pick", "target": "cube"} for i in range(4)]
            (out / c / "results.json").write_text(json.dumps({"episodes": eps}))
    md, js = run.report()
    data = json.loads(js.read_text())
    near = data["against_nearest"]["names_class_tar"]
    assert near["reference"] == "names_lang_frozen" and list(data["against_nearest"]) == ["names_class_tar"]
    assert near["synonyms"]["seed0"] == {"only_first": 1, "only_second": 2, "both": 0, "neither": 1, "sign_test_p": 1.0}
    assert "| names_class_tar | names_lang_frozen | synonyms | seed0 | 0 | 1 | 2 | 1 | 1.000 |" in md.read_text()

    # a second training seed on the same data pools with the first: counts summed, the sign test on the sums
    first = tmp_path / "seed0.json"
    first.write_text(js.read_text())
    with pytest.raises(ConfigError, match="--pool-with"):
        NamesRun(NamesConfig(out=str(tmp_path / "x"), base=str(base), pool_with=[str(tmp_path / "none.json")]))
    cfg.pool_with = [str(first)]
    with pytest.raises(ConfigError, match="repeat"):
        NamesRun(cfg).report()
    cfg.train_seed = 1
    md, js = NamesRun(cfg).report()
    pooled = json.loads(js.read_text())["training_seeds"]
    assert pooled["train_seeds"] == [1, 0] and pooled["pooled_with"] == [str(first)]
    assert pooled["success"]["names_class_tar"]["synonyms"] == {"successes": 4, "episodes": 8}
    assert pooled["against_nearest"]["names_class_tar"]["reference"] == "names_lang_frozen"
    assert pooled["against_nearest"]["names_class_tar"]["synonyms"]["pooled"] == {
        "only_first": 2, "only_second": 4, "both": 0, "neither": 2, "sign_test_p": sign_test(2, 4)}
    assert pooled["against_plain"]["names_lang_frozen"]["templates"]["pooled"]["only_first"] == 4
    text = md.read_text()
    assert "training seed 1;" in text and "## Pooled over training seeds 1 and 0" in text
    assert "| names_class_tar | names_lang_frozen | synonyms | pooled | 0 | 2 | 4 | 2 |" in text
    assert (_p(0.0001), _p(0.0123)) == ("<0.001", "0.012")
    other = json.loads(first.read_text())
    first.write_text(json.dumps({**other, "missing": ["language_plain_seed1"]}))
    with pytest.raises(ConfigError, match="language_plain_seed1"):
        NamesRun(cfg).report()
    other["eval_seeds"] = [0, 1]
    first.write_text(json.dumps(other))
    with pytest.raises(ConfigError, match="eval_seeds"):
        NamesRun(cfg).report()
