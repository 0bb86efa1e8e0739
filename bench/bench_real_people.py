"""Recognition of real people who are not the designer (issue 13): leave-one-person-out.

UTD-MHAD (8 people, Kinect v1) with two cycle sets (``utd-arms``: wave, clap, arm curl onto
the mammoth; ``utd-legs``: jogging and walking in place plus front boxing onto the dinosaur)
and HDM05 (5 actors, optical mocap; squat, hop, rotate arms, jog). Every person serves once as
the designer; the others are the naive users. The protocol is
:mod:`puppetry.design.real_people` (the designer's takes, the users' shuffled sessions, the
labels), the classifier is the one ``puppet design fit`` trains (``--recipe``, default the
design phase's default), scoring is ``puppet design evaluate``'s.

Prints per set and designer the mean per-class accuracy (raw decision, both queue rules), the
pooled Table 5 matrix, false triggers on the other actions and on ReActIdle idle standing,
onset/offset latencies, and the designer's own held-out repetitions; writes
``bench/results/real_people.json``.

    OPENBLAS_NUM_THREADS=1 python bench/bench_real_people.py [--quick] [--sets utd-arms,hdm05]
        [--recipe robust|paper] [--no-self] [--set KEY=VALUE ...]

``--set KEY=VALUE`` overrides one ``[classifier]`` field as DESIGN.toml would (VALUE is JSON:
``--set 'ignore_joints=["legs", "head"]'``); the figures then go to
``bench/results/real_people-<KEY>.json`` and the default run's file stays as it is.

``--quick``: designers 1-2 only, no held-out repetitions, no enrolment (a smoke run).

Performer enrolment (``--no-enrol`` skips it): every user also does each cycle once (their first
repetition), the classifier is refitted with it (``puppet design enrol``), and the user's
session without those repetitions is scored, beside the zero-shot classifier on the same
sessions.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import print_table, write_result
from puppetry.design import real_people as rp
from puppetry.design.classifier import ClassifierConfig

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _overrides(pairs: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` pairs as ClassifierConfig keywords (VALUE parsed as JSON, else a string)."""
    out: dict[str, object] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{pair!r} is not KEY=VALUE")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[key.strip()] = tuple(value) if isinstance(value, list) else value
    return out


#: none_bias values of the operating curve (each session re-decided, no refit; 0.3 is the robust
#: recipe's own). A point read off this curve is chosen on the reported people: it says how far
#: the dial alone can go, it is not a result.
SWEEP_BIASES = (-1.5, -1.0, -0.5, 0.0, 0.3, 0.6, 1.0)


def _print_sweep(rows: list[dict[str, object]], what: str = "operating curve") -> None:
    print(f"  {what} (none_bias: mean per-class raw % / false triggers on other actions %): "
          + ", ".join(f"{r['none_bias']:g}: {r['class_accuracy_raw']:.1f} / {r['false_trigger_other_pct']:.1f}"
                      for r in rows))


def _best_within(curve: list[dict[str, float]], false_max: float = 3.0) -> float:
    """The best mean per-class accuracy among the curve's points whose false triggers on other
    actions are at most ``false_max`` % (NaN when none is)."""
    within = [r["class_accuracy_raw"] for r in curve if r["false_trigger_other_pct"] <= false_max]
    return max(within) if within else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="two designers, no held-out repetitions")
    ap.add_argument("--sets", default="utd-arms,utd-legs,hdm05", help="comma-separated cycle sets")
    ap.add_argument("--recipe", default="robust", choices=("robust", "paper"))
    ap.add_argument("--no-self", action="store_true", help="skip the designer's held-out repetitions")
    ap.add_argument("--no-enrol", action="store_true",
                    help="skip performer enrolment (each user's first repetition of each cycle)")
    ap.add_argument("--data", type=Path, default=DATA, help="folder holding utd-mhad/, hdm05/, reactidle/")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                    help="a [classifier] field for every designer (VALUE as JSON); repeatable")
    args = ap.parse_args(argv)
    try:
        overrides = _overrides(args.overrides)
        config = ClassifierConfig(recipe=args.recipe, **overrides)
    except (TypeError, ValueError) as exc:
        ap.error(f"--set: {exc}")

    t_all = time.perf_counter()
    trainer = rp.default_trainer(config)
    idle = rp.load_idle(args.data / "reactidle", max_s=60.0)
    figures: dict[str, dict[str, float]] = {}
    details: dict[str, object] = {}
    datasets: dict[str, rp.Dataset] = {}
    for name in [s.strip() for s in args.sets.split(",") if s.strip()]:
        cset = rp.CYCLE_SETS[name]
        if cset.dataset not in datasets:
            t0 = time.perf_counter()
            datasets[cset.dataset] = rp.load_dataset(cset.dataset, args.data)
            print(f"loaded {cset.dataset}: {len(datasets[cset.dataset].clips)} clips "
                  f"in {time.perf_counter() - t0:.1f} s", flush=True)
        ds = datasets[cset.dataset]
        designers = ds.people[:2] if args.quick else ds.people
        res = rp.run_lopo(ds, cset, trainer, designers=designers, idle=idle,
                          progress=lambda m: print("  " + m, flush=True), biases=SWEEP_BIASES)
        summ = res.summary()
        pooled = summ["pooled"]
        row: dict[str, float] = {
            "class_acc_raw_pct": pooled["class_accuracy_raw"],
            "class_acc_fast_pct": pooled["class_accuracy_fast"],
            "class_acc_paper_pct": pooled["class_accuracy_paper"],
            "false_other_pct": pooled["false_trigger_other_pct"],
            "false_other_fastQ_pct": pooled["false_trigger_other_fast_pct"],
            "false_idle_pct": pooled["false_trigger_idle_pct"],
            "onset_fast_s": pooled["onset_s_fast"] if pooled["onset_s_fast"] is not None else float("nan"),
            "offset_fast_s": pooled["offset_s_fast"] if pooled["offset_s_fast"] is not None else float("nan"),
            "train_s": pooled["train_s_mean"],
        }
        curve = pooled.get("none_bias_sweep", [])
        # How far the dial alone goes toward the targets (read off the reported people).
        row["curve_best_acc_at_false_le_3_pct"] = _best_within(curve)
        if not (args.quick or args.no_self):
            own = rp.run_designer_self(ds, cset, trainer, designers=designers,
                                       progress=lambda m: print("  " + m, flush=True))
            row["designer_own_reps_pct"] = round(own.class_accuracy("raw"), 2)
            summ["designer_own_reps"] = {
                "class_accuracy_raw": round(own.class_accuracy("raw"), 2),
                "table_raw_pct": np.round(own.table_pct("raw"), 1).tolist(),
                "labels": own.labels,
            }
        if name == "utd-arms" and not args.quick:
            # The robust recipe's summary window and augmentation count were chosen on this set
            # with people s1-s4 only (designers and users); s5-s8 among themselves never took
            # part in that choice: the honest figure for this set.
            held = ds.people[4:]
            res_h = rp.run_lopo(ds, cset, trainer, designers=held, users=held, idle=())
            ph = res_h.summary()["pooled"]
            row["heldout_s5_s8_raw_pct"] = ph["class_accuracy_raw"]
            row["heldout_s5_s8_false_other_pct"] = ph["false_trigger_other_pct"]
            summ["heldout_s5_s8"] = ph
        if not (args.quick or args.no_enrol):
            # Performer enrolment (optional item 7): each user's first repetition of every cycle
            # joins the designer's takes; both figures score the same sessions, which leave
            # those repetitions out.
            zero = rp.run_lopo(ds, cset, trainer, designers=designers, enrol_sessions=True)
            enrolled = rp.run_lopo(ds, cset, trainer, designers=designers, enrol=True,
                                   progress=lambda m: print("  enrolled " + m, flush=True),
                                   biases=SWEEP_BIASES)
            pz, pe = zero.summary()["pooled"], enrolled.summary()["pooled"]
            row["enrol_zero_shot_raw_pct"] = pz["class_accuracy_raw"]
            row["enrolled_raw_pct"] = pe["class_accuracy_raw"]
            row["enrolled_false_other_pct"] = pe["false_trigger_other_pct"]
            row["enrol_fit_s"] = pe["train_s_mean"]
            # The enrolled classifier's own operating curve (enrolment moves the curve; the
            # dial then chooses the point on it, as for the zero-shot one).
            enrolled_curve = pe.get("none_bias_sweep", [])
            row["enrolled_curve_best_acc_at_false_le_3_pct"] = _best_within(enrolled_curve)
            summ["enrolment"] = {"zero_shot_same_sessions": pz, "enrolled": pe}
            _print_sweep(enrolled_curve, "enrolled operating curve")
        figures[name] = row
        details[name] = summ
        print(f"\n{name} pooled Table 5 (raw, % of each true class; rows true, columns decided):")
        labels = pooled["labels"]
        print("            " + " ".join(f"{lab:>9}" for lab in labels))
        for lab, r in zip(labels, pooled["table_raw_pct"]):
            print(f"  {lab:>9} " + " ".join(f"{v:9.1f}" for v in r))
        if curve:
            _print_sweep(curve)
        worst = list(pooled.get("false_trigger_by_action_pct", {}).items())[:6]
        if worst:
            print("  false triggers by other action (%): " + ", ".join(f"{a} {v:.1f}" for a, v in worst))
        print(flush=True)

    print_table(figures, f"Real people, leave-one-person-out ({args.recipe} recipe; "
                         "mean per-class accuracy %, false triggers % of none frames)")
    path = write_result("-".join(["real_people", *sorted(overrides)]), {
        "figures": figures,
        "params": {"recipe": args.recipe, "quick": args.quick, "fps": rp.FPS, "overrides": overrides,
                   "none_bias": config.none_bias, "enrolled_none_bias": config.enrolled_none_bias,
                   "margin_s": rp.MARGIN_S, "settle_s": rp.SETTLE_S, "rest_s": rp.REST_S,
                   "motion_speed_m_s": rp.MOTION_SPEED,
                   "targets": {"class_acc_raw_pct": 90, "false_other_pct": 3, "false_idle_pct": 1,
                               "designer_own_reps_pct": 95}},
        "sets": details,
        "total_s": round(time.perf_counter() - t_all, 1),
    })
    print(f"wrote {path} ({time.perf_counter() - t_all:.0f} s)")
    from tools.viz.real_people import plot_operating_curves

    doc = json.loads(path.read_text())
    try:
        print(f"wrote {plot_operating_curves(doc, path.with_suffix('.png'))}")
    except ValueError as exc:  # no sweep in this run: nothing to draw
        print(f"no plot: {exc}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
