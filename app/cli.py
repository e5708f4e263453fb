"""`tracktune`: the dashboard (default), `solve` a config headless, print the default `config`.

Exit codes: 0 solved, 2 bad input (the message names the field), 1 solver failure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from .config import Config, ConfigError, dump_yaml, load_yaml, write_atomically, write_problem
from .params import PARAMS


def parse_assignments(assignments: list[str]) -> dict[str, object]:
    """`["cost.Q.x=20", "ilqr.ddp=true"]` -> `{"cost.Q.x": 20, "ilqr.ddp": True}` (YAML scalars)."""
    updates: dict[str, object] = {}
    errors = []
    for item in assignments:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            errors.append(("--set", f"expected key.path=value, got {item!r}"))
            continue
        try:
            updates[key] = yaml.safe_load(text) if text.strip() else None
        except yaml.YAMLError:
            updates[key] = text
    if errors:
        raise ConfigError(errors)
    return updates


def resolve_config(path: str | None, assignments: list[str]) -> tuple[Config, Path | None]:
    """The config from an optional file plus `--set` overrides, and the file's folder (path
    files are relative to it)."""
    config = load_yaml(path) if path else Config()
    updates = parse_assignments(assignments)
    if updates:
        config = config.replace(updates)
    return config, (Path(path).resolve().parent if path else None)


def _set_help() -> str:
    return "override a setting, e.g. --set cost.Q.x=20 (keys: tracktune config)"


def _version() -> str:
    """The installed distribution's version (pyproject.toml's)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("tracktune")
    except PackageNotFoundError:  # run from a checkout without an install
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tracktune", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command")
    serve = sub.add_parser("serve", help="launch the dashboard (the default)")
    serve.add_argument("--config", help="start from this YAML config")
    serve.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1: this machine only)")
    serve.add_argument("--port", type=int, default=8080, help="port (the next free one is taken if busy)")
    serve.add_argument(
        "--allow-remote",
        action="store_true",
        help="consent to a --host other machines can reach (no authentication; Save and server paths are then off)",
    )
    serve.add_argument(
        "--save-dir", help="the only folder Save may write to (default: the --config file's folder, else the cwd)"
    )
    serve.add_argument("--data-dir", help="the only folder a path.file typed in the browser is read from")
    solve = sub.add_parser("solve", help="solve a config and print the LQR/iLQR comparison")
    solve.add_argument("config", nargs="?", help="YAML config (default: the built-in defaults)")
    solve.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=_set_help())
    solve.add_argument("--json", metavar="OUT", help="write the full result as tracktune.solve/1 JSON")
    solve.add_argument("--quiet", action="store_true", help="print nothing but errors")
    compare = sub.add_parser("compare", help="Monte Carlo: many noisy closed-loop runs of both controllers")
    compare.add_argument("config", nargs="?", help="YAML config (set plant.process_noise etc. there or with --set)")
    compare.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=_set_help())
    compare.add_argument(
        "--runs", type=int, default=None, help="runs [2, 1000], seeds plant.seed .. +runs-1 (default: montecarlo.runs)"
    )
    _add_pool_arguments(compare, "runs")
    compare.add_argument("--json", metavar="OUT", help="write the per-run metrics and the summary as JSON")
    compare.add_argument("--quiet", action="store_true", help="no progress bar")
    from .tune import DEFAULT_RUNS, DEFAULT_TRIALS  # one default for the CLI and the Auto-tune tab

    tune = sub.add_parser("tune", help="search the weights for the closed loop on the plant (extra: tune)")
    tune.add_argument("config", nargs="?", help="YAML config to start from (its weights are the warm start)")
    tune.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=_set_help())
    tune.add_argument(
        "--free", action="append", default=[], metavar="KEY", help="a setting to search (default: every Q and R weight)"
    )
    tune.add_argument(
        "--objective",
        action="append",
        default=[],
        metavar="METRIC",
        help="metric to minimize (default rms_position_error; twice: a Pareto front)",
    )
    tune.add_argument("--stat", default="mean", help="statistic over the runs: mean, p95 or worst (default mean)")
    tune.add_argument("--controller", default="ilqr", help="ilqr, lqr or mpc (default ilqr)")
    tune.add_argument(
        "--constraint", action="append", default=[], metavar="METRIC<=VALUE", help="bound on another metric's stat"
    )
    tune.add_argument(
        "--runs",
        type=int,
        default=DEFAULT_RUNS,
        help=f"K closed loops per trial, seeds plant.seed .. +K-1 (default {DEFAULT_RUNS})",
    )
    tune.add_argument("--trials", type=int, default=DEFAULT_TRIALS, help=f"trials (default {DEFAULT_TRIALS})")
    tune.add_argument(
        "--sampler", default=None, help="coordinate, cmaes, tpe, gp or random (default coordinate; two objectives: tpe)"
    )
    tune.add_argument("--batch", type=int, default=4, help="trials asked and evaluated together (default 4)")
    tune.add_argument("--seed", type=int, default=0, help="seed of the search (default 0)")
    _add_pool_arguments(tune, "trials")
    tune.add_argument("--out", required=True, metavar="TUNED.yaml", help="write the tuned config here")
    tune.add_argument("--json", metavar="OUT", help="write every trial as tracktune.tune/1 JSON")
    tune.add_argument("--quiet", action="store_true", help="no progress bar")
    config = sub.add_parser("config", help="print the resolved config as YAML (the defaults with no arguments)")
    config.add_argument("config", nargs="?", help="YAML config to resolve")
    config.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=_set_help())
    config.add_argument("--list", action="store_true",
                        help="list every setting with its help, range and default (and its value in CONFIG / --set)")
    export = sub.add_parser("export", help="write one solved controller as a gain schedule (JSON, CSV, NPZ, C)")
    export.add_argument("config", nargs="?", help="YAML config (default: the built-in defaults)")
    export.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=_set_help())
    export.add_argument("--controller", required=True, help="ilqr, lqr or mpc (with mpc.enabled)")
    export.add_argument("--format", required=True, help="json, csv, npz or c (a C99 header)")
    export.add_argument("--out", required=True, metavar="FILE", help="the file to write")
    return parser


def _yaml_scalar(value: object) -> str:
    """A value as YAML writes it (`null`, `false`, `1.0e-06`)."""
    return yaml.safe_dump(value, default_flow_style=True).removesuffix("\n...\n").strip()


def _list_params(config: Config | None = None) -> str:
    """Every setting: its key and help, then (indented under the help) its range and default and, where
    `config` (a CONFIG or `--set` given with `--list`) holds another value, that value."""
    lines = []
    for p in PARAMS.values():
        facts = f"{p.range_text()}; default {_yaml_scalar(p.default)}"
        value = None if config is None else config[p.key]
        if config is not None and value != p.default:
            facts += f"; here {len(value)} points" if p.kind == "points" else f"; here {_yaml_scalar(value)}"
        lines += [f"{p.key:28s} {p.help}", f"{'':28s} {facts}"]
    return "\n".join(lines)


def check_output(argument: str, path: str | None) -> None:
    """Refuse `path` (given as `argument`) before any work when it cannot be written (`config.write_problem`)."""
    problem = None if path is None else write_problem(path)
    if problem:
        raise ConfigError([(argument, problem)])


def write_output(argument: str, path: str, text: str | bytes) -> None:
    """`write_atomically(path, text)`; a failure is a `ConfigError` naming `argument` (exit 2, no traceback)."""
    try:
        write_atomically(path, text, backup=False)
    except OSError as exc:
        raise ConfigError([(argument, f"cannot write {path}: {exc.strerror or exc}")]) from None


def cmd_solve(args: argparse.Namespace) -> int:
    from .report import format_table, solution_json
    from .session import build_scenario, solve

    config, base_dir = resolve_config(args.config, args.set)
    check_output("--json", args.json)
    solution = solve(build_scenario(config, base_dir))
    if args.json:
        write_output("--json", args.json, json.dumps(solution_json(solution)))
    if not args.quiet:
        print(format_table(solution))
    if solution.lqr_error:
        print(f"tracktune: {solution.lqr_error}", file=sys.stderr)
        return 2
    if solution.ilqr.status == "failed":
        print(f"tracktune: iLQR failed: {solution.ilqr.reason}", file=sys.stderr)
        return 1
    return 0


def _count(key: str, value: int | None, argument: str) -> int:
    """`value` checked against the parameter `key`'s range, the error naming `argument`."""
    from .config import coerce

    try:
        return coerce(PARAMS[key], value)
    except ValueError as exc:
        raise ConfigError([(argument, str(exc))]) from None


def _add_pool_arguments(sub: argparse.ArgumentParser, what: str) -> None:
    where = sub.add_mutually_exclusive_group()
    where.add_argument(
        "--jobs", type=int, default=None, help=f"local worker processes for the {what} (default: all cores)"
    )
    where.add_argument(
        "--scheduler", metavar="tcp://HOST:PORT", help=f"evaluate the {what} on this Dask cluster (extra: distributed)"
    )


def _progress_bar(label: str, done: int, total: int, note: str = "") -> None:
    bar = "#" * (30 * done // max(total, 1))
    print(f"\r  {label} [{bar:<30}] {done}/{total}{note}", end="", file=sys.stderr, flush=True)


def cmd_compare(args: argparse.Namespace) -> int:
    from solvers.montecarlo import monte_carlo, summarize

    from .executors import check_jobs, open_pool
    from .metrics import BETTER_THRESHOLD, better, every_run_ran_away, fmt, metric
    from .report import LABELS
    from .session import NOISE_FREE, build_scenario, closed_loop_laws, plant_spec, solve

    config, base_dir = resolve_config(args.config, args.set)
    check_output("--json", args.json)
    runs = config["montecarlo.runs"] if args.runs is None else _count("montecarlo.runs", args.runs, "--runs")
    if args.scheduler is None:
        check_jobs(args.jobs)
    if not plant_spec(config).noisy:  # as the dashboard: every run would be the same
        raise ConfigError([("plant", NOISE_FREE)])
    solution = solve(build_scenario(config, base_dir))
    controllers = closed_loop_laws(solution)  # MPC re-plans on every run's plant

    def progress(done: int, total: int) -> None:
        if not args.quiet:
            _progress_bar("runs", done, total)

    try:
        with open_pool(args.jobs, args.scheduler) as pool:
            values = monte_carlo(
                solution.scenario.problem,
                controllers,
                plant_spec(config),
                runs,
                progress=progress,
                executor=pool.executor,
                workers=pool.workers,
                backend=solution.backends,
            )
    except KeyboardInterrupt:
        print("\ntracktune: cancelled", file=sys.stderr)
        return 130
    if not args.quiet:
        print(file=sys.stderr)
    summary = {name: summarize(v) for name, v in values.items()}
    spec = plant_spec(config)
    print(
        f"{runs} runs on the {spec.kind} plant (noise: {'yes' if spec.noisy else 'no'}, seeds {spec.seed}.."
        f"{spec.seed + runs - 1}; {pool.where}); {solution.scenario.describe()}"
    )
    print("applied controls and true states: effort and cost J are of what the robot ran")
    print(f"better: lowest by more than {100 * BETTER_THRESHOLD:g}% of every other value (≈: all within it)")
    names = list(summary)
    header = ["metric", "stat", *(LABELS[n] for n in names), "better"]
    ran_away = every_run_ran_away(summary)
    rows = []
    for key in summary[names[0]]:
        m = metric(key)
        for i, stat in enumerate(("mean", "p95", "worst")):
            per = {n: summary[n][key][stat] for n in names if key in summary[n]}
            cells = [fmt(m, per[n]) if n in per else "-" for n in names]
            rows.append([m.title if i == 0 else "", stat, *cells, better(m, per, ran_away=ran_away)])
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for r in [header, *rows]:
        print("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))))
    if args.json:
        doc = {
            "schema": "tracktune.compare/1",
            "config": config.nested(),
            "runs": runs,
            "summary": summary,
            "values": {n: {k: v.tolist() for k, v in vals.items() if k != "xy"} for n, vals in values.items()},
        }
        write_output("--json", args.json, json.dumps(doc))
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from .access import TUNNEL_HINT, FileAccess, is_loopback

    host = getattr(args, "host", "127.0.0.1")
    config_path = getattr(args, "config", None)
    remote = not is_loopback(host)
    if remote and not getattr(args, "allow_remote", False):
        raise ConfigError(
            [
                (
                    "--host",
                    f"{host} lets other machines reach the dashboard, which has no authentication: anyone who "
                    "reaches it can change every setting and upload configs. To use it from another machine, "
                    f"keep the default host and tunnel: {TUNNEL_HINT}. To expose it anyway, add --allow-remote "
                    "(Save and server file paths are then off)",
                )
            ]
        )
    port = getattr(args, "port", 8080)
    if not 0 <= port <= 65535:
        raise ConfigError([("--port", f"{port} is out of range; allowed: [0, 65535] (0: any free port)")])
    refusal = _cannot_listen(host)
    if refusal is not None:
        raise ConfigError([("--host", refusal)])
    for flag in ("save_dir", "data_dir"):
        folder = getattr(args, flag, None)
        if folder is not None and not Path(folder).is_dir():
            raise ConfigError([(f"--{flag.replace('_', '-')}", f"{folder} is not a folder")])
    save_dir = getattr(args, "save_dir", None) or (Path(config_path).resolve().parent if config_path else Path.cwd())
    access = FileAccess.remote() if remote else FileAccess.local(Path(save_dir), getattr(args, "data_dir", None))
    from .dashboard import serve

    return serve(config_path=config_path, host=host, port=port, access=access)


def _cannot_listen(host: str) -> str | None:
    """Why this machine cannot listen on `host` (not an address, or not one of its own), or None:
    checked by binding a socket to a free port there, before the server's thread would fail."""
    import socket

    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)[0]
        with socket.socket(family, kind, proto) as probe:
            probe.bind(address)
    except OSError as exc:
        return f"cannot listen on {host!r}: {exc.strerror or exc}"
    return None


def cmd_export(args: argparse.Namespace) -> int:
    from .export import CONTROLLERS, FORMATS, MPC_NOTE, render_policy
    from .session import build_scenario, solve

    errors = []
    if args.controller not in CONTROLLERS:
        errors.append(("--controller", f"{args.controller!r} is not one of {', '.join(CONTROLLERS)}"))
    if args.format not in FORMATS:
        errors.append(("--format", f"{args.format!r} is not one of {', '.join(FORMATS)}"))
    if problem := write_problem(args.out):
        errors.append(("--out", problem))
    if errors:
        raise ConfigError(errors)
    config, base_dir = resolve_config(args.config, args.set)
    solution = solve(build_scenario(config, base_dir))
    try:
        _, content = render_policy(solution, args.controller, args.format)
    except ConfigError as exc:  # name the CLI's argument
        raise ConfigError([(f"--{k}" if k == "controller" else k, message) for k, message in exc.errors]) from None
    write_output("--out", args.out, content)
    if args.controller == "mpc":
        print(f"tracktune: note: {MPC_NOTE}", file=sys.stderr)
    print(f"wrote the {args.controller} gain schedule ({args.format}) to {args.out}; {solution.scenario.describe()}")
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    import signal
    import threading

    from .executors import check_jobs, open_pool
    from .tune import (
        TuneSpec,
        check_tuning,
        default_sampler,
        metric_names,
        parse_constraint,
        result_json,
        run_tuning,
        tuned_yaml,
    )

    config, base_dir = resolve_config(args.config, args.set)
    errors: list[tuple[str, str]] = []  # every reason at once

    def gathered(check: Callable[[], Any]) -> Any:
        try:
            return check()
        except ConfigError as exc:
            errors.extend(exc.errors)
            return None

    gathered(lambda: check_output("--out", args.out))
    gathered(lambda: check_output("--json", args.json))
    if args.scheduler is None:
        gathered(lambda: check_jobs(args.jobs))
    metrics = metric_names(config, base_dir)
    objectives = tuple(args.objective) or ("rms_position_error",)
    constraints = [gathered(lambda c=c: parse_constraint(c, metrics)) for c in args.constraint]
    spec = TuneSpec(
        free=tuple(args.free),
        objectives=objectives,
        stat=args.stat,
        controller=args.controller,
        constraints=tuple(c for c in constraints if c is not None),
        runs=args.runs,
        trials=args.trials,
        sampler=args.sampler or default_sampler(len(objectives)),
        seed=args.seed,
        batch=args.batch,
    )
    gathered(lambda: check_tuning(config, spec, base_dir))  # before any trial: a refusal costs nothing
    if errors:
        raise ConfigError(errors)
    cancel = threading.Event()

    def interrupted(signum, frame) -> None:  # first Ctrl-C: finish the running batch, keep the best
        cancel.set()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        print("\ntracktune: stopping after the running trials (Ctrl-C again to abort)", file=sys.stderr)

    def progress(done: int, total: int, best, trials) -> None:
        if not args.quiet:
            note = f"  best {best.values[0]:#.5g} (trial {best.number})" if best is not None else ""
            _progress_bar("trials", done, total, note)

    previous = signal.signal(signal.SIGINT, interrupted)
    try:
        with open_pool(args.jobs, args.scheduler) as pool:
            result = run_tuning(config, spec, pool.executor, progress, cancel, base_dir)
    except KeyboardInterrupt:
        print("\ntracktune: aborted", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGINT, previous)
    if not args.quiet:
        print(file=sys.stderr)
    print(_tune_summary(result, pool.where))  # first: the tuned values are on screen whatever the writes do
    write_output("--out", args.out, tuned_yaml(result))
    if args.json:
        write_output("--json", args.json, json.dumps(result_json(result)))
    return 0 if result.best else 1


def _tune_summary(result, where: str) -> str:
    from .tune import heldout_name  # the tune extra's module: imported where tuning ran

    spec = result.spec
    failed = sum(t.error is not None for t in result.trials)
    lines = [
        f"{len(result.trials)} trials ({failed} failed{', cancelled' if result.cancelled else ''})"
        f" with {result.sampler}"
        f" on {where} in {result.elapsed_s:.1f} s; {spec.stat} over seeds {result.train_seeds.start}.."
        f"{result.train_seeds.stop - 1} (train) and {result.heldout_seeds.start}..{result.heldout_seeds.stop - 1}"
        " (held out)"
    ]
    if not result.best:
        lines.append("no trial met the constraints" if result.trials else "no trial finished")
        return "\n".join(lines)
    start = next((t for t in result.trials if t.number == 0 and t.error is None), None)
    header = ["", *(f"{o} train" for o in spec.objectives), *(f"{o} held-out" for o in spec.objectives)]
    rows = []
    if start is not None:
        held = result.heldout.get("start", {})
        rows.append(
            [
                "start",
                *(f"{v:#.5g}" for v in start.values),
                *(f"{held.get(o, float('nan')):#.5g}" for o in spec.objectives),
            ]
        )
    for t in result.best:
        held = result.heldout.get(heldout_name(result, t), {})
        rows.append(
            [
                f"trial {t.number}",
                *(f"{v:#.5g}" for v in t.values),
                *(f"{held.get(o, float('nan')):#.5g}" for o in spec.objectives),
            ]
        )
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for r in [header, *rows]:
        lines.append(
            "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True)))
        )
    best = result.best[0]
    lines.append("tuned: " + ", ".join(f"{k}={v:.4g}" for k, v in best.params.items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        code = _run(args)
        sys.stdout.flush()  # here, not at exit: a reader that left (`| head`) is handled below
        return code
    except BrokenPipeError:  # `tracktune solve | head`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _run(args: argparse.Namespace) -> int:
    try:
        if args.command == "solve":
            return cmd_solve(args)
        if args.command == "compare":
            return cmd_compare(args)
        if args.command == "export":
            return cmd_export(args)
        if args.command == "tune":
            return cmd_tune(args)
        if args.command == "config":
            if args.list:
                given = args.config is not None or bool(args.set)
                print(_list_params(resolve_config(args.config, args.set)[0] if given else None))
                return 0
            print(dump_yaml(resolve_config(args.config, args.set)[0]), end="")
            return 0
        return cmd_serve(args)
    except ConfigError as exc:
        for key, message in exc.errors:
            print(f"tracktune: {key}: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
