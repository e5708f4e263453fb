"""`tracktune`: the dashboard (default), `solve` a config headless, print the default `config`.

Exit codes: 0 solved, 2 bad input (the message names the field), 1 solver failure.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml

from .config import Config, ConfigError, dump_yaml, load_yaml, write_atomically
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tracktune", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command")
    serve = sub.add_parser("serve", help="launch the dashboard (the default)")
    serve.add_argument("--config", help="start from this YAML config")
    serve.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1: this machine only)")
    serve.add_argument("--port", type=int, default=8080, help="port (the next free one is taken if busy)")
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
    config = sub.add_parser("config", help="print the resolved config as YAML (the defaults with no arguments)")
    config.add_argument("config", nargs="?", help="YAML config to resolve")
    config.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=_set_help())
    config.add_argument("--list", action="store_true", help="list every setting with its range and help")
    return parser


def _list_params() -> str:
    return "\n".join(f"{p.key:28s} {p.range_text():34s} default {p.default!r:12} {p.help}" for p in PARAMS.values())


def cmd_solve(args: argparse.Namespace) -> int:
    from .report import format_table, solution_json
    from .session import build_scenario, solve

    config, base_dir = resolve_config(args.config, args.set)
    solution = solve(build_scenario(config, base_dir))
    if args.json:
        write_atomically(args.json, json.dumps(solution_json(solution)), backup=False)
    if not args.quiet:
        print(format_table(solution))
    if solution.lqr_error:
        print(f"tracktune: {solution.lqr_error}", file=sys.stderr)
        return 2
    if solution.ilqr.status == "failed":
        print(f"tracktune: iLQR failed: {solution.ilqr.info['reason']}", file=sys.stderr)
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
    from solvers.montecarlo import RecedingHorizon, monte_carlo, summarize

    from .executors import check_jobs, open_pool
    from .report import LABELS
    from .session import build_scenario, ilqr_options, plant_spec, solve

    config, base_dir = resolve_config(args.config, args.set)
    runs = config["montecarlo.runs"] if args.runs is None else _count("montecarlo.runs", args.runs, "--runs")
    if args.scheduler is None:
        check_jobs(args.jobs)
    solution = solve(build_scenario(config, base_dir))
    controllers: dict = {"lqr": solution.lqr} if solution.lqr else {}
    controllers["ilqr"] = solution.ilqr
    if solution.mpc is not None:  # MPC re-plans on every run's plant
        controllers["mpc"] = RecedingHorizon(config["mpc.horizon"], ilqr_options(config), solution.ilqr.plan_controls)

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
    names = list(summary)
    header = ["metric"] + [f"{LABELS[n]} {s}" for n in names for s in ("mean", "p95", "worst")]
    rows = [
        [key] + [f"{summary[n][key][s]:.4g}" for n in names for s in ("mean", "p95", "worst")]
        for key in summary[names[0]]
    ]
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
        write_atomically(args.json, json.dumps(doc), backup=False)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "solve":
            return cmd_solve(args)
        if args.command == "compare":
            return cmd_compare(args)
        if args.command == "config":
            if args.list:
                print(_list_params())
                return 0
            print(dump_yaml(resolve_config(args.config, args.set)[0]), end="")
            return 0
        from .dashboard import serve

        return serve(
            config_path=getattr(args, "config", None),
            host=getattr(args, "host", "127.0.0.1"),
            port=getattr(args, "port", 8080),
        )
    except ConfigError as exc:
        for key, message in exc.errors:
            print(f"tracktune: {key}: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
