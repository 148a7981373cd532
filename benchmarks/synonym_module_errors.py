"""What naming the target by a synonym does to a policy's modules on recorded frames: held-out module
errors of one checkpoint with the recorded instructions and, on the same frames, with the target
named by a synonym.

    python benchmarks/synonym_module_errors.py --policy checkpoints/panda_small --robot panda \
        --episodes 30 --seed 1 --data runs/synonym_heldout --out benchmarks/results/synonym_module_errors

Records `--episodes` episodes of all three tasks with the held-out phrasings (`modattn-data record
--instructions eval`) and labels them, unless `--data` holds the recording that these options make
(its commands are kept in `<data>/recording.json`; another recording there is refused), then runs
`python -m modattn_data.eval.module_errors` on every frame twice: with the recorded sentences, and
with `--synonyms FILE` (each sentence's template object phrase replaced by one of the target's
synonyms). In closed loop a synonym changes what the policy does next, and so the frames it sees;
here the frames are the expert's, so the difference is the sentence's alone. Writes `<out>.json` and
`<out>.md`: the command, commit, machine, the recording's commands, and per condition LANG accuracy,
TAR2D's attention peak on the target patch and its uv error, and the TAR3D error, overall and per
target object.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments.common import git_commit, machine  # noqa: E402
from modattn_data.eval.module_errors import ModuleErrorsConfig, module_errors  # noqa: E402
from modattn_data.runner import bin_path  # noqa: E402

METRICS = (("LANG_acc", "LANG accuracy", "pct"), ("TAR2D_attn_peak_acc", "TAR2D attention peak on the target", "pct"),
           ("TAR2D_err_uv", "TAR2D uv error (image fractions)", "uv"), ("TAR3D_err_m", "TAR3D error (cm)", "cm"))


def recording_commands(args: argparse.Namespace, data: Path) -> list[list[str]]:
    raw, lab = data / "raw", data / "labeled"
    mdata = bin_path("modattn-data")
    return [[mdata, "record", "--robot", args.robot, "--task", "all", "--episodes", str(args.episodes),
             "--root", str(raw), "--repo-id", f"modattn/{args.robot}_synonym_heldout", "--camera-size",
             str(args.camera_size), "--workers", str(args.workers), "--seed", str(args.seed), "--instructions", "eval",
             "--quiet"],
            [mdata, "label", "--root", str(raw), "--out", str(lab)]]


def fmt(value: float | None, kind: str) -> str:
    if value is None:
        return "n/a"
    return {"pct": f"{100 * value:.1f}%", "uv": f"{value:.3f}", "cm": f"{100 * value:.2f}"}[kind]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True, help="a ModAttn checkpoint folder")
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--camera-size", type=int, default=128, help="what the policy was trained on")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--synonyms", default=str(ROOT / "experiments" / "data" / "object_synonyms.tsv"))
    ap.add_argument("--data", default="runs/synonym_heldout", help="where the recording and its labels go")
    ap.add_argument("--out", default="benchmarks/results/synonym_module_errors")
    args = ap.parse_args()
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    if not Path(args.synonyms).is_file():
        ap.error(f"--synonyms {args.synonyms}: no such file (object<TAB>synonym lines)")
    t0 = time.time()
    data = Path(args.data)
    cmds = recording_commands(args, data)
    lab, made_by = data / "labeled", data / "recording.json"
    wanted = [shlex.join(c) for c in cmds]
    if not (lab / "meta" / "info.json").is_file():
        for cmd in cmds:
            subprocess.run(cmd, check=True)
        made_by.write_text(json.dumps(wanted, indent=2) + "\n")
    elif not made_by.is_file() or json.loads(made_by.read_text()) != wanted:
        ap.error(f"--data {data} holds a recording this script did not make with these options "
                 f"(its commands are in {made_by}); pass another --data or delete that folder")
    conditions = {}
    for name, synonyms in (("recorded", None), ("synonyms", args.synonyms)):
        cfg = ModuleErrorsConfig(policy=Path(args.policy), root=lab, last_fraction=1.0,
                                 synonyms=Path(synonyms) if synonyms else None)
        conditions[name] = module_errors(cfg)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    command = shlex.join(["python", "benchmarks/synonym_module_errors.py", *sys.argv[1:]])
    meta = {"command": command, "commit": git_commit(), "machine": machine(), "seconds": round(time.time() - t0),
            "recording": wanted, "policy": args.policy, "conditions": conditions}
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")

    rec, syn = conditions["recorded"], conditions["synonyms"]
    lines = ["# Held-out module errors with the target named by a synonym", "",
             f"`{command}` (commit {meta['commit']}, {meta['machine']}); policy `{args.policy}`, "
             f"{rec['frames']} frames of {args.episodes} {args.robot} episodes recorded with the held-out phrasings "
             f"(seed {args.seed}); synonyms `{Path(args.synonyms).name}` (sha256 {syn['synonyms']['sha256'][:12]}…).", "",
             "| module figure | recorded sentences | target named by a synonym |", "| --- | --- | --- |"]
    lines += [f"| {title} | {fmt(rec.get(k), kind)} | {fmt(syn.get(k), kind)} |" for k, title, kind in METRICS]
    lines += ["", "Per target object (the recorded sentences → a synonym):", "",
              "| object | frames | TAR2D attention peak | TAR2D uv error (image fractions) | TAR3D error (cm) |", "| --- | --- | --- | --- | --- |"]
    for obj, r in rec.get("per_target", {}).items():
        s = syn["per_target"].get(obj, {})
        cells = [f"{fmt(r.get(k), kind)} → {fmt(s.get(k), kind)}" for k, _, kind in METRICS[1:]]
        lines.append(f"| {obj} | {r['frames']} | " + " | ".join(cells) + " |")
    lines += ["", "The recording:", "", *[f"    {c}" for c in meta["recording"]], ""]
    out.with_suffix(".md").write_text("\n".join(lines))
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
