"""The demo's ``report.md``: what is compared, what each figure means, what to expect.

Written for someone who reads only the report: it names the models and policies, defines every
metric as this package computes it, says what the demo's scale can and cannot show, and puts
the paper's, the pretrained model's and the demo's own TFVT figures side by side.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from policies.experiments.table1 import LOBBIES, PAPER, SCALES

METRICS = """\
- **P, R, F1 (step level)**: every 0.25 s decision step of the test episodes is a sample; it is
  positive when the scripted expert starts an interaction there. Precision = share of the steps
  where the model fires that are expert triggers, recall = share of expert triggers where it
  fires, F1 their harmonic mean; the model fires when its trigger probability is >= H, the
  max-F1 threshold on its *validation* episodes (never the test ones). Test episodes hold
  about 60 negatives per positive, as the paper's test set.
- **AP**: area under the step precision-recall curve over all thresholds (scikit-learn's
  average precision; no threshold chosen). **AR**: mean recall over the thresholds 0.05, 0.10,
  ..., 0.95, as the paper's public evaluation script computes it.
- **Modes** (Table I): *trigger_only* fires on the trigger head; *actor_only* on the action
  head's top-5 sampled pick not being NULL (the paper's); *actor_calibrated* when
  1 - p(NULL) >= a validation threshold (ours); *trigger_actor* needs both.
- **Event level**: a firing within +-0.5 s of an expert trigger counts once; *busy*: after it
  fires the robot is busy for the picked action's duration (the steps inside start nothing),
  as it is when it acts.
- **Success rate** (user study): share of receptive visitors (lost, photo-taking,
  approaching) who came within the social zone (3.6 m) and engaged with the robot.
  **Annoyance rate**: share of visitors' responses that were annoyed. **False-greeting rate**:
  share of started actions that addressed nobody receptive. **Latency**: seconds from a
  receptive visitor entering the social zone to the robot's first action addressed to them.
  **Episode reward**: the env's reward summed over an episode.
- **[low, high]**: 95% intervals: percentile bootstrap over episodes for the rates, over
  greetings for the latency (so never below 0), normal approximation for the mean reward.
"""


def _f(x: Any) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def _pct(v: tuple) -> str:
    m, lo, hi = v
    if math.isnan(m):
        return "-"
    return f"{100 * m:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def _comparison(table: dict[str, Any], record: dict[str, Any] | None, test_note: str) -> str:
    """TFVT's trigger-only row: the paper's, the pretrained model's, the demo's own."""
    head = ("| TFVT, trigger-only | test data | " + " | ".join(
        f"{lob[0].upper()} {m}" for lob in LOBBIES for m in ("P", "R", "AP", "AR", "F1"))
        + " |")
    lines = [head, "|---|---|" + "---:|" * 10]
    keys = ("precision", "recall", "ap", "ar", "f1")
    paper = PAPER[("TFVT-HRI", "trigger_only")]
    lines.append("| paper (ICRA 2021) | real lobby recordings | "
                 + " | ".join(_f(x) for lob in paper for x in lob) + " |")
    if record is not None:
        off = record["results"]["offline"]
        seeds = record["results"]["seeds"]
        n = {lob: seeds[lob]["test"][1] - seeds[lob]["test"][0] + 1 for lob in LOBBIES}
        lines.append(f"| pretrained (shipped) | its held-out test episodes ({n['a_lobby']} + "
                     f"{n['b_lobby']}) | " + " | ".join(
                         _f(off[lob]["trigger_only"][k]) for lob in LOBBIES for k in keys)
                     + " |")
    own = table["rows"][("TFVT-HRI", "trigger_only")]
    lines.append(f"| trained by this demo | {test_note} | "
                 + " | ".join(_f(own[lob].get(k)) for lob in LOBBIES for k in keys) + " |")
    return "\n".join(lines)


def _reading(rows: dict[str, dict[str, tuple]]) -> str:
    """One sentence on the study: the pretrained TFVT (or the demo's) against the reactive."""
    model = next((r for r in rows if r.startswith("TFVT (pretrained")), None) or next(
        (r for r in rows if r.startswith("TFVT")), None)
    reactive = next((r for r in rows if r.startswith("reactive")), None)
    if model is None or reactive is None:
        return ""
    m, r = rows[model]["success"], rows[reactive]["success"]
    if math.isnan(m[0]) or math.isnan(r[0]):
        return ""
    paper = " (the paper's study: proactive 100%, reactive 80% of visitors served)"
    if m[1] > r[2]:
        verdict = "higher, and the 95% intervals do not overlap, as in the paper" + paper
    elif m[2] < r[1]:
        verdict = "lower, and the 95% intervals do not overlap, unlike the paper" + paper
    else:
        verdict = ("not clearly different: the 95% intervals overlap (more episodes, "
                   "`lobby-sim evaluate-online --episodes`, narrow them)")
    return (f"{model} engaged {_pct(m)} of the receptive visitors, the reactive policy "
            f"{_pct(r)}: {verdict}. Its annoyance rate was {_pct(rows[model]['annoyance'])} "
            "(the reactive policy, which only answers, never annoys).")


def demo_report(table: dict[str, Any], rows: dict[str, dict[str, tuple]], online_table: str,
                facts: dict[str, Any], out: Path) -> str:
    """The text of ``report.md`` (see the module docstring)."""
    from policies.train.pretrained import pretrained_record

    scale = facts["scale"]
    sc = SCALES[scale]
    record = pretrained_record() if facts["pretrained"] else None
    counts = json.loads((out / "table1" / "table1.json").read_text())["counts"]
    pos = {lob: counts[lob]["train"]["positives"] for lob in LOBBIES}
    test_pos = {lob: counts[lob]["test"]["positives"] for lob in LOBBIES}
    stamps = facts["stage_seconds"]
    lines = [
        "# lobby-sim demo report", "",
        f"Scale `{scale}`; wall time {facts['wall_seconds'] / 60:.1f} min ("
        + ", ".join(f"{k} {v / 60:.1f} min" for k, v in stamps.items()) + ").", "",
        "![the A-lobby from above](lobby.png)", "",
        "## What is compared", "",
    ]
    if record is not None:
        tr = record["training"]
        n_train = sum(len(s["train_seeds"]) for s in tr["splits"])
        lines.append(
            f"- **TFVT (pretrained)**: the model shipped with the package "
            f"(`policies.load_pretrained()`, `--policy pretrained`), behaviour-cloned on "
            f"{n_train} expert episodes of both lobbies ({tr['train_samples_per_epoch']} "
            f"samples per epoch, {tr['bc_config']['epochs']} epochs, "
            f"{tr['wall_seconds'] / 60:.0f} min of training on 2 CPU cores); "
            "[docs/pretrained.md](../docs/pretrained.md) has how it was made and its full "
            "results. This is what a competent TFVT does here.")
    lines += [
        f"- **TFVT (trained by this demo)**: the same model trained from nothing in this run at "
        f"scale `{scale}` (:data:`policies.experiments.table1.SCALES`): {sc.train_episodes} "
        f"training episodes per lobby ({pos['a_lobby']} + {pos['b_lobby']} expert triggers), "
        f"{sc.epochs} epochs, {sc.feature_dim}-d appearance features. It shows how a model is "
        "made (data, behaviour cloning, evaluation, study), not how good one can be: with a "
        "few dozen positives expect trigger F1 near 0-0.3 and many false greetings. "
        "`lobby-sim table1 --scale small` (about an hour) gives "
        "[docs/table1_small.md](../docs/table1_small.md).",
        "- **Table I's other rows** (the ablations, the single-frame model and the R(2+1)D-style "
        "video baseline) are trained at the same tiny scale: their differences are noise here.",
        "- **reactive (wake word)**: the paper's control condition: never initiates, answers a "
        "visitor who stands in front of it and addresses it.",
        "- **expert (scripted)**: the rule-based labeller the models imitate; it reads the "
        "simulator's ground truth, so it is a reference, not a competitor.", "",
        "## What the figures mean", "", METRICS,
        "## Offline: when to greet", "",
        _comparison(table, record, f"this demo's {sc.test_episodes} + {sc.test_episodes} test "
                    f"episodes ({test_pos['a_lobby']} + {test_pos['b_lobby']} positives)"), "",
        "The paper's figures come from its real-lobby dataset (~3900 positives) and are shown "
        "for orientation, not as the same task. The demo's own test set is a few dozen "
        "positives: one more or one fewer hit moves its F1 by several points.", "",
        f"### The small Table I of this run (scale `{scale}`)", "",
        table["text"].split("\n", 2)[2].split("## The paper's Table I")[0].strip(), "",
        "![TFVT BC loss curve](loss_curve.png) ![precision-recall, A-lobby](pr_a_lobby.png)", "",
        f"## Simulated user study (A-lobby, {facts['episodes']} held-out episodes, seeds "
        f"{facts['seed']}-{facts['seed'] + facts['episodes'] - 1})", "",
        "Every policy acts on the same seeded episodes; each TFVT at its A-lobby threshold "
        "chosen on validation seeds: the pretrained one at the threshold of highest episode "
        "reward in the user study on validation seeds (`lobby-sim choose-threshold`), the "
        "demo's own at its max-F1 point on its validation episodes.", "", online_table, "",
        _reading(rows), "",
        "![rates](online/online.png)", "",
        "## Recording", "",
        ("The pretrained TFVT" if facts["pretrained"] else "TFVT (trained by this demo)")
        + f" acting in the A-lobby for {facts['record_seconds']:.0f} s "
        f"({facts['greetings']} actions), with its trigger probability, threshold and target "
        "probabilities over time: open it with", "",
        f"    rerun {facts['recording']}", "",
        "The paper's Table I in full is in `table1/table1.md`.",
    ]
    return "\n".join(lines) + "\n"
