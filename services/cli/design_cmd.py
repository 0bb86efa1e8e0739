"""``puppet design``: the design phase (paper section 4) from the command line.

- ``puppet design fit DESIGN.toml -o PROFILE [--report DIR] [--recipe paper|robust]``: fit the
  direct mapping and the motion classifier from the designer's takes, write the puppet profile
  and (with ``--report``) a Markdown report with PNG plots;
- ``puppet design evaluate PROFILE --performance REC.mcap --labels LABELS [--rest REC.mcap]
  [--json] [--rule paper|fast]``: the profile's classifier on a labelled performance: per-class
  frame accuracy (paper Table 5 style) and onset/offset latency per class; without ``--rest``
  the performer is calibrated as the live classify service does it (on their first still
  second, :mod:`puppetry.classify.calibration`), so the figures are the live stack's;
  ``--sweep-none-bias 0:1:0.1 [--max-false-triggers PCT] [--plot FILE.png]``: the same
  recording at every bias instead (the recall / false-trigger trade, and the point to run);
- ``puppet design enrol DESIGN.toml --performer NAME --rest REST.mcap --take CYCLE=FILE ...
  -o PROFILE [--save]``: performer enrolment: refit with a new performer's own takes (each
  cycle done once) besides the designer's;
- ``puppet design example CREATURE -o DIR [--seed N] [--free-s S]``: synthetic designer takes, a
  ready DESIGN.toml and a labelled naive-user test recording, to try the two commands above
  (``--free-s``: also S seconds of designer free motion as a ``mimics = "none"`` take).

The DESIGN.toml and labels formats are documented in ``docs/design-toml.md``. Errors print
``puppet design: error: ...`` and exit with status 2.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from puppetry.design.example import EXAMPLE_FREE_S, write_example

if TYPE_CHECKING:
    from puppetry.design.operating_point import OperatingPoint

TOPIC = "capture.skeleton"
EXIT_ERROR = 2
#: ``FILE@START:END`` in ``puppet design enrol --take`` (seconds from the take's first frame).
_CROP = re.compile(r"@(\d+(?:\.\d*)?):(\d+(?:\.\d*)?)$")


class _CliError(Exception):
    pass


def _fail(msg: str) -> int:
    print(f"puppet design: error: {msg}", file=sys.stderr)
    return EXIT_ERROR


# -- fit ---------------------------------------------------------------------------------------


def _fit_with_bar(spec: Any, quiet: bool, cv: bool) -> tuple[Any, Any]:
    """:func:`fit_profile` under a progress bar (on stderr)."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn

    from puppetry.design.fit import fit_profile

    with Progress(
        TextColumn("[bold]design fit[/bold] {task.description:<12}"),
        BarColumn(),
        TaskProgressColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=False,
        disable=quiet,
    ) as bar:
        task = bar.add_task("load", total=1.0)

        def progress(stage: str, fraction: float) -> None:
            bar.update(task, completed=fraction, description=stage)

        profile, report = fit_profile(spec, progress=progress, cv=cv)
        bar.update(task, completed=1.0, description="done")
    return profile, report


def _wrote(profile: Any, report: Any, out: Path) -> None:
    print(f"wrote profile {out} ({report.creature}, {len(profile.dof_names)} DOFs, "
          f"{len(profile.feature_spec['names'])} features, classes "
          f"{', '.join(report.classes)}, recipe {report.recipe}) in {report.total_s:.2f} s")


def _cmd_fit(args: argparse.Namespace) -> int:
    from puppetry.design.fit import DesignError
    from puppetry.design.spec import DesignSpecError, load_design
    from puppetry.profile import ProfileError

    try:
        spec = load_design(args.design)
        if args.recipe:
            spec = spec.with_recipe(args.recipe)
        profile, report = _fit_with_bar(spec, args.quiet, cv=not args.no_cv)
        out = profile.save(args.output)
        _wrote(profile, report, out)
        print(f"ROM check: median per-DOF correlation {report.median_rom_correlation():.3f}")
        if args.report:
            from tools.viz.design_report import write_report

            path = write_report(report, args.report, profile_path=out)
            print(f"wrote report {path}")
    except (DesignSpecError, DesignError, ProfileError, OSError) as exc:
        return _fail(str(exc))
    return 0


# -- enrol -------------------------------------------------------------------------------------


def _cropped(arg: str, flag: str, file: str, entry: dict[str, Any]) -> str:
    """``file`` less its ``@START:END`` crop, which goes into ``entry`` (seconds)."""
    crop = _CROP.search(file)
    if crop:
        file = file[: crop.start()]
        entry["start_s"], entry["end_s"] = float(crop.group(1)), float(crop.group(2))
        if entry["end_s"] <= entry["start_s"]:
            raise _CliError(f"{flag} {arg!r}: the crop's end ({crop.group(2)} s) must come after "
                            f"its start ({crop.group(1)} s)")
    return file


def _enrol_entries(design: Path, rest: str, takes: list[str], topic: str | None,
                   none: Sequence[str] = ()) -> list[dict[str, Any]]:
    """The ``[[take]]`` tables of ``puppet design enrol``'s arguments (paths as the file will
    hold them: relative to the DESIGN.toml's folder when inside it)."""

    def rel(file: str) -> str:
        p = Path(file).resolve()
        try:
            return str(p.relative_to(design.parent.resolve()))
        except ValueError:
            return str(p)

    out: list[dict[str, Any]] = [{"file": rel(rest), "mimics": "rest"}]
    for t in takes:
        cycle, sep, file = t.partition("=")
        if not sep or not cycle.strip() or not file.strip():
            raise _CliError(f"--take {t!r}: expected CYCLE=FILE[@START:END] (for example "
                            "walk=bob_walk.mcap or walk=bob_session.mcap@3:8)")
        entry: dict[str, Any] = {"mimics": f"cycle:{cycle.strip()}"}
        file = _cropped(t, "--take", file, entry)
        out.append({"file": rel(file.strip()), **entry})
    for t in none:
        if not t.strip() or t.strip().startswith("@"):
            raise _CliError(f"--none {t!r}: expected FILE[@START:END] (for example bob_free.mcap)")
        entry = {"mimics": "none"}
        file = _cropped(t, "--none", t, entry)
        out.append({"file": rel(file.strip()), **entry})
    if topic is not None:
        for e in out:
            e["topic"] = topic
    return out


def _cmd_enrol(args: argparse.Namespace) -> int:
    import tomllib

    from puppetry.classify.model import MotionClassifier
    from puppetry.design.fit import DesignError
    from puppetry.design.session import DesignFileError, enrol_design
    from puppetry.design.spec import DesignSpecError, design_from_dict
    from puppetry.profile import ProfileError

    design = Path(args.design)
    who = args.performer.strip()
    try:
        if not who:
            raise _CliError("--performer must be a non-empty name")
        if not args.take and not args.none:
            raise _CliError("give at least one --take CYCLE=FILE (the performer doing that cycle once) "
                            "or --none FILE (the performer moving freely, doing no cycle)")
        text = design.read_text(encoding="utf-8")
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise DesignSpecError(f"{design}: not valid TOML ({exc})") from None
        entries = _enrol_entries(design, args.rest, args.take, args.topic, args.none)
        old = doc.get("take", [])
        kept = [t for t in old if not (isinstance(t, dict) and t.get("performer") == who)]
        doc["take"] = [*kept, *({**e, "performer": who} for e in entries)]
        spec = design_from_dict(doc, design.parent, str(design))
        spec.path = design.resolve()
        profile, report = _fit_with_bar(spec, args.quiet, cv=False)
        out = profile.save(args.output)
        _wrote(profile, report, out)
        others = [p for p in spec.performers if p != who]
        bias = MotionClassifier.from_arrays(profile.classifier).none_bias
        print(f"enrolled {who!r}: {len(args.take)} cycle take(s), {len(args.none)} none take(s) and a rest take"
              + (f" (also enrolled: {', '.join(others)})" if others else "")
              + f"; operating point none_bias {bias:g} (enrolled_none_bias; to choose another, sweep it on a "
                "rehearsal: puppet design evaluate --sweep-none-bias)")
        if args.save:
            new_text, replaced = enrol_design(text, who, entries, str(design))
            tmp = design.with_name(design.name + ".tmp")
            tmp.write_text(new_text, encoding="utf-8")
            tmp.replace(design)
            print(f"saved the enrolment in {design}"
                  + (f" (replacing {replaced} earlier take(s) of {who!r})" if replaced else ""))
    except (DesignSpecError, DesignError, DesignFileError, ProfileError, _CliError, OSError) as exc:
        return _fail(str(exc))
    return 0


# -- evaluate ----------------------------------------------------------------------------------


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from puppetry.design.fit import DesignError
    from puppetry.design.profile_eval import evaluate_profile
    from puppetry.profile import ProfileError

    if args.sweep_none_bias is not None:
        return _cmd_sweep(args)
    for flag, value in (("--plot", args.plot), ("--max-false-triggers", args.max_false_triggers)):
        if value is not None:
            return _fail(f"{flag} goes with --sweep-none-bias (e.g. --sweep-none-bias 0:1:0.1)")
    try:
        ev = evaluate_profile(args.profile, args.performance, args.labels, args.rest,
                              rules=(args.rule,), rest_s=args.rest_s, settle_s=args.settle,
                              none_bias=args.none_bias)
    except (ProfileError, DesignError, _CliError, OSError) as exc:
        return _fail(str(exc))
    except ValueError as exc:  # labels file problems
        return _fail(str(exc))
    if args.json:
        print(ev.to_json())
    else:
        print(ev.format_text())
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    """``evaluate --sweep-none-bias``: one row per bias, the point to run, optionally a plot."""
    import json

    from puppetry.design.fit import DesignError
    from puppetry.design.operating_point import choose, parse_biases
    from puppetry.design.profile_eval import sweep_profile
    from puppetry.profile import ProfileError

    if args.none_bias is not None:
        return _fail("--none-bias and --sweep-none-bias do not go together: the sweep sets the bias")
    cap = args.max_false_triggers
    if cap is not None and not (math.isfinite(cap) and 0.0 <= cap <= 100.0):
        return _fail(f"--max-false-triggers must be a percentage from 0 to 100, got {cap!r}")
    if args.plot is not None and Path(args.plot).suffix.lower() != ".png":
        return _fail(f"--plot writes a PNG: give a file name ending in .png, got {args.plot!r}")
    try:
        biases = parse_biases(args.sweep_none_bias)
        points, meta = sweep_profile(args.profile, args.performance, args.labels, biases,
                                     rest=args.rest, rule=args.rule, rest_s=args.rest_s,
                                     settle_s=args.settle)
    except (ProfileError, DesignError, _CliError, OSError, ValueError) as exc:
        return _fail(str(exc))
    chosen = choose(points, cap)
    own = float(meta["profile_none_bias"])
    plot = None
    if args.plot is not None:
        from tools.viz.operating_point import plot_sweep

        try:
            plot = plot_sweep(points, args.plot, own, chosen, title=f"{Path(args.performance).name}: "
                              f"none_bias sweep (rest: {meta['rest']})")
        except OSError as exc:
            return _fail(f"cannot write the plot: {exc}")
    if args.json:
        doc = {"points": [p.to_dict() for p in points], "chosen": None if chosen is None else chosen.to_dict(),
               "max_false_triggers_pct": cap, "plot": None if plot is None else str(plot), **meta}
        print(json.dumps(doc, indent=2))
        return 0
    print(_sweep_table(points, own, chosen))
    print(f"recording {args.performance}, rest: {meta['rest']}; raw decision, queue rule {args.rule!r}")
    if chosen is None:
        print(f"no bias keeps false triggers at or under {cap:g} %: try lower biases (the sweep's "
              f"lowest, {points[0].none_bias:g}, gave {points[0].false_trigger_pct:.1f} %)")
    else:
        why = ("best mean per-class accuracy" if cap is None
               else f"best cycle recall with false triggers <= {cap:g} %")
        print(f"chosen: none_bias {chosen.none_bias:g} ({why}: class accuracy {chosen.class_accuracy:.1f} %, "
              f"cycle recall {chosen.cycle_recall:.1f} %, false triggers {chosen.false_trigger_pct:.1f} %)")
        print(f"to run it: none_bias = {chosen.none_bias:g} in the launch file's [services.classify.config]"
              f" (the profile's own is {own:g})")
    if plot is not None:
        print(f"wrote {plot}")
    return 0


def _sweep_table(points: list[OperatingPoint], own: float, chosen: OperatingPoint | None) -> str:
    """The sweep as a text table; ``*`` marks the profile's own bias, ``>`` the chosen one."""
    names = list(points[0].recall)
    w = max(6, *(len(n) for n in names)) + 1
    head = (f"  {'bias':>6} {'class':>7} {'recall':>7} {'false':>7}" + "".join(n.rjust(w) for n in names)
            + f" {points[0].rule + ' acc':>10} {'onset':>6}")
    lines = [head, f"  {'':>6} {'acc %':>7} {'mean %':>7} {'trig %':>7}" + " " * (w * len(names))
             + f" {'%':>10} {'s':>6}"]

    def f(v: float, spec: str) -> str:
        return format(v, spec) if math.isfinite(v) else "-"

    for p in points:
        mark = (">" if chosen is not None and p is chosen else " ") + ("*" if abs(p.none_bias - own) < 1e-9 else " ")
        lines.append(f"{mark}{p.none_bias:6g} {f(p.class_accuracy, '7.1f')} {f(p.cycle_recall, '7.1f')} "
                     f"{f(p.false_trigger_pct, '7.1f')}" + "".join(f(p.recall[n], f'{w}.1f') for n in names)
                     + f" {f(p.rule_class_accuracy, '10.1f')} {f(p.onset_s, '6.2f')}")
    lines.append("  * the profile's own none_bias" + ("   > the chosen one" if chosen is not None else ""))
    return "\n".join(lines)


# -- example -----------------------------------------------------------------------------------


def _cmd_example(args: argparse.Namespace) -> int:
    try:
        paths = write_example(args.creature, args.output, seed=args.seed, free_s=args.free_s)
    except KeyError as exc:
        return _fail(str(exc.args[0]) if exc.args else str(exc))
    except OSError as exc:
        return _fail(str(exc))
    from services.cli.hints import puppet_command

    d = Path(args.output)
    puppet = puppet_command()
    print(f"wrote {len(paths)} files to {d}; try:")
    print(f"  {puppet} design fit {d / 'DESIGN.toml'} -o {d / 'profile.puppet'} --report {d / 'report'}")
    print(f"  {puppet} design evaluate {d / 'profile.puppet'} --performance {paths['user']} "
          f"--labels {paths['labels']} --rest {paths['user_rest']}")
    return 0


# -- registration ------------------------------------------------------------------------------


def _fitting(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments every fitting verb takes: the DESIGN.toml, the profile out, -q."""
    parser.add_argument("design", help="DESIGN.toml (docs/design-toml.md)")
    parser.add_argument("-o", "--output", required=True, help="profile file to write")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return parser


def register(subparsers: Any) -> None:
    """Add ``puppet design {fit,enrol,evaluate,example,record}``."""
    p = subparsers.add_parser("design", help="design phase: fit and evaluate puppet profiles",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="design_command", metavar="ACTION", required=True)

    f = _fitting(sub.add_parser("fit", help="fit a puppet profile from a DESIGN.toml"))
    f.add_argument("--report", default=None, metavar="DIR", help="write report.md and plots here")
    f.add_argument("--recipe", choices=("paper", "robust"), default=None,
                   help="classifier recipe (default: the file's, else robust)")
    f.add_argument("--no-cv", action="store_true",
                   help="skip the cross-validated confusion matrix (faster)")
    f.set_defaults(func=_cmd_fit)

    n = _fitting(sub.add_parser(
        "enrol", help="refit a profile with a new performer's own takes (each cycle once)",
        description="Performer enrolment: the performer stands still for a rest take and does "
        "each cycle once (about 5 s each, recorded with `puppet record` or `puppet design "
        "record`); the profile is refitted with the designer's takes plus these, which the "
        "classifier sees through the performer's own calibration. Live, give the performer's "
        "rest (`puppet rest capture`) as usual. --none adds takes of them moving freely (the "
        "motions the show must ignore; a crew member may give only these). --save keeps the "
        "takes in the DESIGN.toml ([[take]] tables with performer = NAME) so later fits include them."))
    n.add_argument("--performer", required=True, help="the performer's name")
    n.add_argument("--rest", required=True, help="recording of the performer standing at rest")
    n.add_argument("--take", action="append", default=[], metavar="CYCLE=FILE[@START:END]",
                   help="the performer doing CYCLE once (repeat per cycle; @START:END crops, in "
                        "seconds from the recording's first frame)")
    n.add_argument("--none", action="append", default=[], metavar="FILE[@START:END]",
                   help="the performer moving freely, doing none of the cycles (repeatable): the "
                        "motions the show must ignore, None data for the classifier. A crew member "
                        "may give only these and a rest take")
    n.add_argument("--topic", default=None, help="skeleton topic of the recordings")
    n.add_argument("--save", action="store_true",
                   help="also add the takes to the DESIGN.toml (replacing this performer's earlier ones)")
    n.set_defaults(func=_cmd_enrol)

    e = sub.add_parser(
        "evaluate", help="score a profile's classifier on a labelled recording",
        description="Score a profile's classifier on a labelled recording (Table 5-style "
        "confusion, onset/offset latencies). Calibration (rest-pose tuning): on --rest, or the "
        "first --rest-s seconds, else as the live classify service calibrates (auto_calibrate, "
        "launch/demo.toml): uncalibrated until the performer first stands still for a second, "
        "then on that second; so without --rest the figures are what the live stack does.")
    e.add_argument("profile")
    e.add_argument("--performance", required=True, help="recording (.mcap) to classify")
    e.add_argument("--labels", required=True, help="labels file (CSV or TOML)")
    e.add_argument("--rest", default=None,
                   help="the performer's rest recording (calibration; as `performer = NAME` live)")
    e.add_argument("--rest-s", type=float, default=None, metavar="S",
                   help="without --rest: calibrate on the performance's first S seconds instead "
                        "(default: the live auto-calibration, on the first still second)")
    e.add_argument("--rule", choices=("paper", "fast"), default="paper", help="queue rule")
    e.add_argument("--settle", type=float, default=0.0,
                   help="leave the first seconds of each segment out of the tables")
    e.add_argument("--none-bias", type=float, default=None, metavar="B",
                   help="the classifier's operating point instead of the profile's (as the classify "
                        "service's none_bias): lower, fewer false triggers; higher, more cycle recall")
    e.add_argument("--sweep-none-bias", default=None, metavar="START:STOP:STEP",
                   help="score the recording at every none_bias of START:STOP:STEP (or B1,B2,...) "
                        "instead: the recall / false-trigger trade, and the point to run (a negative START "
                        "needs the = form: --sweep-none-bias=-1:1:0.25)")
    e.add_argument("--max-false-triggers", type=float, default=None, metavar="PCT",
                   help="with the sweep: choose the best cycle recall whose false triggers (%% of "
                        "None frames given a cycle) stay at or under PCT (default: the best mean "
                        "per-class accuracy)")
    e.add_argument("--plot", default=None, metavar="FILE.png",
                   help="with the sweep: draw the trade curve and per-class recall to FILE.png")
    e.add_argument("--json", action="store_true", help="JSON output")
    e.set_defaults(func=_cmd_evaluate)

    x = sub.add_parser("example", help="write a synthetic design example to try fit/evaluate")
    x.add_argument("creature")
    x.add_argument("-o", "--output", required=True, help="output directory")
    x.add_argument("--seed", type=int, default=0)
    x.add_argument("--free-s", type=float, default=EXAMPLE_FREE_S, metavar="S",
                   help="also write S seconds of designer free motion (free.mcap, mimics = \"none\"; "
                        "default %(default)g: off)")
    x.set_defaults(func=_cmd_example)

    from services.cli.design_record import register_record  # puppet design record

    register_record(sub)


def main(argv: list[str] | None = None) -> int:
    """``python -m services.cli.design_cmd ...`` (same as ``puppet design ...``)."""
    parser = argparse.ArgumentParser(prog="puppet")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["design", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())

