"""The `qpclbf` command: run a shipped scenario (or a scenario file) and write its results."""

import argparse
import os
import sys


def _enable_x64():
    import jax

    # Experiments run in float64 (STYLE.md §4); the library itself never changes this setting.
    jax.config.update("jax_enable_x64", True)


def main(argv=None) -> int:
    """Entry point of `qpclbf`."""
    parser = argparse.ArgumentParser(prog="qpclbf", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scenario and write <out>/<name>.json plus PNG figures")
    run.add_argument("scenario", help="a shipped scenario name (see `qpclbf list`) or a path to a .toml file")
    run.add_argument("--out", default="results", help="output folder (default: ./results)")
    run.add_argument("--quick", action="store_true", help="reduced horizon and grid, for smoke tests")
    run.add_argument("--float32", action="store_true", help="run in float32 instead of float64")
    run.add_argument("--quiet", action="store_true", help="no progress messages")
    rep = sub.add_parser("reproduce", help="run every registered thesis experiment and write <out>/report.md")
    rep.add_argument("--out", default="reproduction", help="report folder (default: ./reproduction)")
    rep.add_argument("--chapter", type=int, default=None, help="only this thesis chapter")
    rep.add_argument("--quick", action="store_true", help="reduced horizons and grids (a smoke run, not the thesis comparison)")
    rep.add_argument("--jobs", type=int, default=None, help="experiments run at once, one process each (default: CPU count)")
    rep.add_argument("--quiet", action="store_true", help="no progress messages")
    sub.add_parser("list", help="list the shipped scenarios")
    check = sub.add_parser("check", help="validate a scenario file without running it")
    check.add_argument("scenario")
    tune = sub.add_parser("tune", help="tune a scenario's gains by gradient and compare with a grid search (same run count)")
    tune.add_argument("scenario", help="a scenario with a tuning preset (see `qpclbf tune --list`)", nargs="?")
    tune.add_argument("--out", default="results", help="output folder (default: ./results)")
    tune.add_argument("--quick", action="store_true", help="reduced horizon, batch and grid, for smoke tests")
    tune.add_argument("--steps", type=int, default=None, help="gradient steps (default: as many as grid points)")
    tune.add_argument("--lr", type=float, default=None, help="Adam step in the log-gains (default: the preset's)")
    tune.add_argument("--list", action="store_true", help="list the scenarios with a tuning preset")
    tune.add_argument("--quiet", action="store_true", help="no progress messages")
    args = parser.parse_args(argv)
    if args.command == "tune":
        return _tune(args)

    from .experiments import Progress, available_scenarios, load_scenario, run_scenario

    if args.command == "reproduce":
        from .experiments import reproduce

        _enable_x64()
        try:
            jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1)
            report = reproduce(args.out, chapter=args.chapter, quick=args.quick, jobs=jobs,
                               progress=Progress(enabled=not args.quiet))
        except ValueError as err:
            print(f"qpclbf: {err}", file=sys.stderr)
            return 2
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
    try:
        scenario = load_scenario(args.scenario)
    except ValueError as err:
        print(f"qpclbf: {err}", file=sys.stderr)
        return 2
    if args.command == "check":
        print(f"{scenario.name}: OK ({len(scenario.variants)} variant(s), runner {scenario.runner})")
        return 0
    if not args.float32:
        _enable_x64()
    output = run_scenario(scenario, args.out, quick=args.quick, progress=Progress(enabled=not args.quiet))
    print(output["table"])
    print(f"\nwrote {args.out}/{scenario.name}.json and " + ", ".join(f"{args.out}/{f}" for f in output["figures"]))
    return 0


def _tune(args) -> int:
    from .experiments import Progress
    from .tuning import available_presets, format_tuning, run_tuning

    if args.list or args.scenario is None:
        print("\n".join(available_presets()))
        return 0 if args.list else 2
    if args.scenario not in available_presets():
        print(f"qpclbf: no tuning preset for {args.scenario!r}; presets: {available_presets()}", file=sys.stderr)
        return 2
    if args.steps is not None and args.steps < 1:
        print(f"qpclbf: --steps must be >= 1, got {args.steps}", file=sys.stderr)
        return 2
    _enable_x64()
    output = run_tuning(args.scenario, args.out, quick=args.quick, max_steps=args.steps, learning_rate=args.lr,
                        progress=None if args.quiet else Progress())
    print(format_tuning(output))
    print(f"\nwrote {output['json']} and " + ", ".join(f"{args.out}/{f}" for f in output["figures"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
