"""The `qpclbf` command: run a shipped scenario (or a scenario file) and write its results.

Exit status: 0 success; 1 a reproduced experiment failed, or an internal error (a traceback); 2 a user
error (bad file, flag or value, unusable --out, an existing result without --force, a run that would
not fit in memory), reported as one line on stderr (`--debug` adds the traceback); 130 interrupted
(Ctrl-C), with the run's manifest entry marked `interrupted`.

Results are written atomically and recorded in `<out>/manifest.json` (command, package version,
scenario hash, status complete / interrupted / failed, start and end time); an existing result is
never overwritten without --force.
"""

import argparse
import math
import os
import shlex
import sys
import traceback

from ._interrupt import sigint_latched

_FORCE_HELP = "overwrite a result of the same name already in --out (without it an existing result is never overwritten)"


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (`qpclbf run: error: ...`), exit status 2."""

    def error(self, message):
        """Print one line naming the flag and what it accepts, and exit with status 2."""
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an int >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an int >= 1, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _enable_x64():
    import jax

    # Experiments run in float64 (STYLE.md §4); the library itself never changes this setting.
    jax.config.update("jax_enable_x64", True)


def _parser() -> argparse.ArgumentParser:
    common = _Parser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the traceback of an error instead of its one-line message")
    parser = _Parser(prog="qpclbf", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", default=False,
                        help="show the traceback of an error instead of its one-line message")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", parents=[common], help="run a scenario and write <out>/<name>.json plus PNG figures")
    run.add_argument("scenario", help="a shipped scenario name (see `qpclbf list`) or a path to a .toml file")
    run.add_argument("--out", default="results", help="output folder (default: ./results), created if missing")
    run.add_argument("--force", action="store_true", help=_FORCE_HELP)
    run.add_argument("--quick", action="store_true", help="reduced horizon and grid, for smoke tests")
    run.add_argument("--batch", type=_positive_int, default=None,
                     help="surface runs: grid cells per vmapped call (bounded memory, progress per batch); default: one call")
    run.add_argument("--float32", action="store_true", help="run in float32 instead of float64")
    run.add_argument("--quiet", action="store_true", help="no progress messages")
    rep = sub.add_parser("reproduce", parents=[common], help="run every registered thesis experiment and write <out>/report.md")
    rep.add_argument("--out", default="reproduction", help="report folder (default: ./reproduction)")
    rep.add_argument("--force", action="store_true", help="overwrite a report and experiment results already in --out "
                     "(without it nothing is overwritten and the command refuses before running anything)")
    rep.add_argument("--chapter", type=int, default=None, help="only this thesis chapter")
    rep.add_argument("--quick", action="store_true", help="reduced horizons and grids (a smoke run, not the thesis comparison)")
    rep.add_argument("--jobs", type=_positive_int, default=None,
                     help="experiments run at once, one process each (default: CPU count)")
    rep.add_argument("--quiet", action="store_true", help="no progress messages")
    sub.add_parser("list", parents=[common], help="list the shipped scenarios")
    check = sub.add_parser("check", parents=[common], help="validate a scenario file without running it")
    check.add_argument("scenario")
    tune = sub.add_parser("tune", parents=[common],
                          help="tune a scenario's gains by gradient and compare with a grid search (same run count)")
    tune.add_argument("scenario", help="a scenario with a tuning preset (see `qpclbf tune --list`)", nargs="?")
    tune.add_argument("--out", default="results", help="output folder (default: ./results)")
    tune.add_argument("--force", action="store_true", help=_FORCE_HELP)
    tune.add_argument("--quick", action="store_true", help="reduced horizon, batch and grid, for smoke tests")
    tune.add_argument("--steps", type=_positive_int, default=None, help="gradient steps, >= 1 (default: as many as grid points)")
    tune.add_argument("--lr", type=_positive_float, default=None,
                      help="Adam step in the log-gains, a finite number > 0 (default: the preset's); recorded in the JSON")
    tune.add_argument("--list", action="store_true", help="list the scenarios with a tuning preset")
    tune.add_argument("--quiet", action="store_true", help="no progress messages")
    return parser


def _one_line(err: BaseException) -> str:
    if isinstance(err, OSError) and err.filename is not None:
        text = f"{err.filename}: {err.strerror or err}"
    else:
        text = str(err) or type(err).__name__
    return " ".join(text.split())


def _is_out_of_memory(err: BaseException) -> bool:
    return isinstance(err, MemoryError) or "RESOURCE_EXHAUSTED" in str(err)


def main(argv=None) -> int:
    """Entry point of `qpclbf` (returns the exit status)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exit_:  # --help (0) or a one-line usage error (2): a status, for callers of main()
        return exit_.code if isinstance(exit_.code, int) else 2
    args.command_line = shlex.join(["qpclbf", *argv])  # recorded in the manifests
    try:
        with sigint_latched():  # Ctrl-C stops the run even where compiled code swallows the first KeyboardInterrupt
            return _dispatch(args)
    except BrokenPipeError:  # `qpclbf list | head`: the reader left; not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print("qpclbf: interrupted; the run is marked 'interrupted' in its folder's manifest.json", file=sys.stderr)
        return 130
    except (ValueError, OSError, MemoryError, RuntimeError) as err:
        out_of_memory = _is_out_of_memory(err)
        if isinstance(err, RuntimeError) and not out_of_memory:
            raise  # an internal error: its traceback, exit status 1
        if args.debug:
            traceback.print_exc()
        message = _one_line(err)
        if out_of_memory:
            message = f"out of memory: {message}; use --batch (run) or a smaller grid"
        print(f"qpclbf: {message}", file=sys.stderr)
        return 2


def _dispatch(args) -> int:
    if args.command == "tune":
        return _tune(args)

    from .experiments import Progress, available_scenarios, load_scenario, run_scenario

    if args.command == "reproduce":
        from .experiments import reproduce
        from .experiments._results import prepare_out_dir

        prepare_out_dir(args.out)
        _enable_x64()
        jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1)
        report = reproduce(args.out, chapter=args.chapter, quick=args.quick, jobs=jobs,
                           progress=Progress(enabled=not args.quiet), force=args.force, command=args.command_line)
        failed = [e["name"] for e in report["experiments"] if e["status"] != "ok"]
        print(f"wrote {args.out}/report.md: {len(report['experiments'])} experiments, "
              f"findings {report['totals']['claims_held']} held, {report['totals']['claims_not_held']} not held, "
              f"{report['totals']['claims_not_tested']} not tested; sanity checks {report['totals']['construction_held']} held, "
              f"{report['totals']['construction_failed']} failed"
              + (f"; FAILED: {', '.join(failed)}" if failed else ""))
        return 1 if failed else 0
    if args.command == "list":
        for name in available_scenarios():
            s = load_scenario(name)
            print(f"{name:<32} {s.figure:<28} {s.title}")
        return 0
    scenario = load_scenario(args.scenario)
    if args.command == "check":
        print(f"{scenario.name}: OK ({len(scenario.variants)} variant(s), runner {scenario.runner})")
        return 0
    if not args.float32:
        _enable_x64()
    output = run_scenario(scenario, args.out, quick=args.quick, progress=Progress(enabled=not args.quiet),
                          force=args.force, batch_size=args.batch, command=args.command_line)
    print(output["table"])
    print(f"\nwrote {args.out}/{scenario.name}.json and " + ", ".join(f"{args.out}/{f}" for f in output["figures"])
          + f" (recorded in {args.out}/manifest.json)")
    return 0


def _tune(args) -> int:
    from pathlib import Path

    from .experiments import Progress
    from .experiments._results import result_run
    from .tuning import available_presets, format_tuning, run_tuning

    if args.list or args.scenario is None:
        print("\n".join(available_presets()))
        if args.list:
            return 0
        print("qpclbf tune: error: give a scenario with a tuning preset (listed above) or --list", file=sys.stderr)
        return 2
    if args.scenario not in available_presets():
        raise ValueError(f"tune: no tuning preset for {args.scenario!r}; presets: {available_presets()}")
    _enable_x64()
    name = f"{args.scenario}_tuning"
    with result_run(args.out, name, files=[f"{name}.json"], force=args.force, command=args.command_line,
                    info={"kind": "tune", "scenario": args.scenario, "quick": args.quick}) as staging:
        output = run_tuning(args.scenario, staging, quick=args.quick, max_steps=args.steps, learning_rate=args.lr,
                            progress=None if args.quiet else Progress())
    print(format_tuning(output))
    print(f"\nwrote {args.out}/{Path(output['json']).name} and " + ", ".join(f"{args.out}/{f}" for f in output["figures"])
          + f" (recorded in {args.out}/manifest.json)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
