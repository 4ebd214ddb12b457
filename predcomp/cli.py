"""Command-line interface: parses arguments, calls the library, prints results.

This is the only module that prints or configures logging. Every `PredcompError`
becomes a plain message and its exit code; anything else is a bug and is raised.
Subcommands import their library modules lazily so `predcomp --help` stays fast.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable, Sequence

from predcomp import __version__
from predcomp.errors import PredcompError

Handler = Callable[[argparse.Namespace], int]


def _cmd_validate(args: argparse.Namespace) -> int:
    from predcomp.scenario import load_scenarios

    scenarios = load_scenarios(args.paths)
    for sc in scenarios:
        print(f"ok  {sc.source}  ({sc.name}, {sc.road_type}, {sc.reference.maneuver})")
    print(f"{len(scenarios)} scenario file(s) valid")
    return 0


def _cmd_init(args: argparse.Namespace) -> int:
    from pathlib import Path

    from predcomp.shipped import init_folder

    for folder in init_folder(Path(args.dir), force=args.force):
        print(f"wrote {folder}/")
    print(f"next: cd {args.dir} && predcomp validate scenarios/ && predcomp evaluate --out results/")
    return 0


def _cmd_nets_build(args: argparse.Namespace) -> int:
    from pathlib import Path

    from predcomp.road.nets import build_all, check_all

    root = Path(args.dir)
    if args.check:
        results = check_all(root)
        for r in results:
            print(f"{'ok  ' if r.ok else 'DIFF'}  {r.name}")
            for line in r.differences:
                print(f"      {line}")
        bad = [r.name for r in results if not r.ok]
        if bad:
            print(f"{len(bad)} net(s) differ from a fresh build: {', '.join(bad)} (run `predcomp nets build`)")
            return 1
        print(f"{len(results)} net(s) match a fresh build")
        return 0
    for net in build_all(root):
        print(f"built {net}")
    return 0


def _cmd_nets_generate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from predcomp.road.netgen import generate_all

    for path in generate_all(Path(args.dir)):
        print(f"wrote {path}")
    return 0


def _cmd_vehicle_list(args: argparse.Namespace) -> int:
    from predcomp.vehicle.vehicles import DEFAULT_PRESET, PRESET_NAMES, preset

    for name in PRESET_NAMES:
        v = preset(name)
        tag = "  (default)" if name == DEFAULT_PRESET else ""
        print(f"{name:<16} {v.mass_kg:7.1f} kg  L={v.wheelbase_m:.3f} m{tag}")
    return 0


def _cmd_vehicle_show(args: argparse.Namespace) -> int:
    import json

    from predcomp.vehicle.vehicle_file import load_vehicle
    from predcomp.vehicle.vehicles import describe

    info = describe(load_vehicle(args.name))
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    for key, value in info.items():
        if isinstance(value, dict):
            print(f"{key}:")
            for k, v in value.items():
                print(f"  {k:<36} {v}")
        else:
            print(f"{key:<38} {value}")
    return 0


def _cmd_vehicle_validate(args: argparse.Namespace) -> int:
    import json

    from predcomp.vehicle.handling import format_validation, validate_vehicle, validation_markdown
    from predcomp.vehicle.vehicle_file import base_preset, load_vehicle
    from predcomp.vehicle.vehicles import PRESET_NAMES

    names = [args.name] if args.name else list(PRESET_NAMES)
    results = [validate_vehicle(load_vehicle(n), vehicle_class=base_preset(n)) for n in names]
    if args.json:
        print(json.dumps(results if len(results) > 1 else results[0], indent=2))
    elif args.markdown:
        print(validation_markdown(results))
    else:
        print("\n\n".join(format_validation(r) for r in results))
    return 0 if all(r["all_ok"] for r in results) or not args.strict else 1


def _cmd_maneuver(args: argparse.Namespace) -> int:
    import math
    from pathlib import Path

    from predcomp.errors import UsageError
    from predcomp.vehicle.openloop import run_maneuver
    from predcomp.vehicle.vehicle_file import load_vehicle
    from predcomp.vehicle.vehicles import DEFAULT_PRESET

    vehicle = load_vehicle(args.vehicle or DEFAULT_PRESET)
    problems = []
    if not (math.isfinite(args.speed_mps) and 0.0 < args.speed_mps <= 60.0):
        problems.append(f"--speed-mps: must be in (0, 60], got {args.speed_mps}")
    if not (math.isfinite(args.mu) and 0.0 < args.mu <= 2.0):
        problems.append(f"--mu: must be in (0, 2], got {args.mu}")
    out = Path(args.out)
    if not out.parent.is_dir():
        problems.append(f"--out: folder {str(out.parent)!r} does not exist")
    if problems:
        raise UsageError("\n".join(problems))
    kwargs: dict[str, float] = {"dt_s": args.dt_s}
    if args.kind == "step-steer" and args.duration_s is not None:
        kwargs["duration_s"] = args.duration_s
    if args.kind == "sine-steer" and args.freq_hz is not None:
        kwargs["freq_hz"] = args.freq_hz
    if args.kind == "ramp-steer" and args.steer_rate_degps is not None:
        kwargs["steer_rate_radps"] = math.radians(args.steer_rate_degps)
    if args.kind == "constant-radius" and args.radius_m is not None:
        kwargs["radius_m"] = args.radius_m
    steer = math.radians(args.steer_deg) if args.steer_deg is not None else None
    try:
        df = run_maneuver(args.kind, vehicle, args.speed_mps, mu=args.mu, steer_rad=steer, **kwargs)
    except ValueError as exc:
        raise UsageError(f"maneuver {args.kind}: {exc}") from exc
    df.to_csv(out, index=False)
    a = df.attrs
    print(
        f"wrote {out}: {len(df)} rows, {df['time_s'].iloc[-1]:.2f} s, {a['vehicle']}, mu={a['mu']:g}, "
        f"max |lat accel| {df['lat_accel_mps2'].abs().max():.3f} m/s^2, outcome: {a['reason']}"
    )
    return 0 if a["ok"] else 1


def _summary_line(m: dict) -> str:
    x80 = m.get("lat_err_at_x80_m")
    x80_text = f"  e@X80 {x80:+.3f} m" if isinstance(x80, float) and x80 == x80 else ""
    window = m.get("maneuver_rms_lat_err_m")
    window_text = (f"  manoeuvre RMS {window:.3f} m" if isinstance(window, float) and window == window else "")
    return (f"{m['scenario']:24s} {m['controller']:13s} {m['status']:14s} "
            f"run RMS {m['rms_lat_err_m']:.3f} m  max {m['max_abs_lat_err_m']:.3f} m{window_text}{x80_text}  "
            f"steer {m['max_abs_steer_rad']:.3f} rad  QP fails {m['qp_fail_count']}  "
            f"{_times(m['realtime_factor'])} real time")


def _times(factor: float) -> str:
    """A real-time factor as text: whole numbers from 10x, two significant digits below
    (a slow run on a large net shows 0.2x, not 0x)."""
    return f"{factor:.0f}x" if factor >= 10 else f"{factor:.2g}x"


def _cmd_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from predcomp.control.controller_spec import check_controller_names
    from predcomp.control.controllers import COMPENSATED
    from predcomp.errors import ScenarioError
    from predcomp.experiments.results import check_run_out, run_folder_name, write_run
    from predcomp.scenario import load_scenarios
    from predcomp.sim.cosim import run_scenario
    from predcomp.sim.driver import make_controller_stack
    from predcomp.sim.records import COMPLETED

    from predcomp.scenario import with_settings

    scenarios = [with_settings(sc, args.settings) for sc in load_scenarios(args.scenarios)]
    controllers = args.controller or ["mpc"]
    check_controller_names(controllers)
    for name in controllers:  # a user's controller imports and builds before anything runs
        if ":" in name:
            make_controller_stack(scenarios[0], name)
    check_run_out(Path(args.out), args.overwrite)
    from predcomp.learning.estimators import load_estimators

    estimators = load_estimators(args.model) if args.model else None
    if args.model and any(name in COMPENSATED for name in controllers):
        from predcomp.learning.estimators import load_model
        from predcomp.scenario import model_feature_problems

        by_path = {path: load_model(path) for path in args.model}
        problems = [p for sc in scenarios for p in model_feature_problems(sc, by_path)]
        if problems:
            raise ScenarioError(problems)
    watch = _watch_settings(args)
    if watch is not None:
        _require_display()
        if watch.screenshot_dir is not None:
            watch.screenshot_dir.mkdir(parents=True, exist_ok=True)  # a path the OS refuses exits 2 (main)
    out = Path(args.out)
    single = len(scenarios) == 1 and len(controllers) == 1
    failures = sumo_errors = 0
    for sc in scenarios:
        for name in controllers:
            watcher = None
            if watch is not None:
                from predcomp.sim.watch import Watcher

                watcher = Watcher(watch)
            result = run_scenario(sc, name, seed=args.seed, backend=args.backend,
                                  estimators=estimators, watch=watcher)
            run_dir = out if single else out / run_folder_name(sc.name, result.metrics["controller"])
            write_run(run_dir, result.trace, result.metrics)
            print(_summary_line(result.metrics))
            if result.outcome.status != COMPLETED:
                failures += 1
                print(f"    {result.outcome.reason}")
            if watcher is not None:
                print(f"    {watcher.summary()}")
            if result.window is not None:
                print("    sumo-gui stays open: close its window to go on (--gui-quit closes it at the end)",
                      flush=True)
                try:
                    result.window.wait()
                finally:  # interrupted: close the window too
                    if result.window.poll() is None:
                        result.window.kill()
                        result.window.wait()
            if result.outcome.status == "sumo_error":
                sumo_errors += 1
    print(f"results in {out}/" + ("" if single else "<scenario>__<controller>/") +
          " (trace.csv, metrics.json)")
    if sumo_errors:  # SUMO failed (to start, or while running): never a success
        print(f"{sumo_errors} run(s) ended with a SUMO error", file=sys.stderr)
        return 1
    return 1 if failures and args.strict else 0


def _watch_settings(args: argparse.Namespace):
    """The `predcomp.sim.watch.WatchSettings` of ``run``'s --gui options, or None without --gui."""
    from pathlib import Path

    from predcomp.errors import UsageError

    given = [flag for flag, value in (("--gui-speed", args.gui_speed), ("--gui-quit", args.gui_quit),
                                      ("--gui-screenshot", args.gui_screenshot)) if value not in (None, False)]
    if not args.gui:
        if given:
            raise UsageError(f"{given[0]} needs --gui")
        return None
    from predcomp.sim.watch import WatchSettings

    speed = 1.0 if args.gui_speed is None else args.gui_speed
    if not speed > 0:  # NaN too
        raise UsageError(f"--gui-speed: must be > 0 (multiples of real time), got {args.gui_speed}")
    period = args.gui_screenshot_period_s
    if not (period > 0 and period < float("inf")):
        raise UsageError(f"--gui-screenshot-period-s: must be > 0 s, got {period}")
    shots = None
    if args.gui_screenshot is not None:
        shots = Path(args.gui_screenshot)
        if shots.exists() and not shots.is_dir():
            raise UsageError(f"--gui-screenshot: {shots} exists and is not a folder")
    return WatchSettings(speed=speed, quit_at_end=args.gui_quit, screenshot_dir=shots,
                         screenshot_period_s=period)


def _require_display() -> None:
    """sumo-gui needs a display: refuse --gui up front instead of an empty result."""
    from predcomp.errors import UsageError

    if sys.platform.startswith(("win", "darwin")):
        return
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise UsageError("--gui: no display (DISPLAY is not set), so sumo-gui cannot open a window; "
                         "run without --gui, or under a virtual display (xvfb-run predcomp run ...)")


def _cmd_collect(args: argparse.Namespace) -> int:
    from pathlib import Path

    from predcomp.errors import UsageError
    from predcomp.experiments.results import write_atomic
    from predcomp.experiments.runs import collect
    from predcomp.scenario import load_scenarios

    out = Path(args.out)
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: folder {out.parent} does not exist")
    from predcomp.scenario import with_settings

    scenarios = [with_settings(sc, args.settings) for sc in load_scenarios(args.scenarios)]
    table, metrics = collect(scenarios, args.controller, seed=args.seed)
    write_atomic(out, table.to_csv(index=False, float_format="%.9g"))
    for m in metrics:
        print(_summary_line(m))
        if m["status"] != "completed":
            print(f"    {m['reason']}")
    print(f"wrote {out}: {len(table)} rows from {len(scenarios)} run(s)")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from predcomp.experiments.reproduce import train_files
    from predcomp.learning.training import TrainSettings

    settings = TrainSettings(feature_set=args.features,
                             hidden_nodes=None if args.hidden == "auto" else int(args.hidden),
                             seed=args.seed, **({"c_grid": tuple(args.C)} if args.C else {}))
    table, written, choices = train_files(args.data, args.out, settings)
    print(table)
    print(f"final models: {choices}")
    for f in written:
        print(f"wrote {f}")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from pathlib import Path

    from predcomp.errors import UsageError
    from predcomp.experiments.reproduce import ReproduceSettings, reproduce
    from predcomp.learning.training import TrainSettings

    if args.runs < 1 or args.workers < 1:
        raise UsageError(f"--runs and --workers must be >= 1, got {args.runs} and {args.workers}")
    settings = ReproduceSettings(train=TrainSettings(seed=args.seed), figures=not args.no_figures,
                                 robust_runs=args.runs, workers=args.workers, tune_mpc=not args.no_tuning,
                                 settings_file=Path(args.settings) if args.settings else None)
    result = reproduce(Path(args.out), settings, progress=print)
    for name, t in {**result["targets"], **result.get("robust_targets", {})}.items():
        print(f"{'reached' if t['reached'] else 'MISSED '}  {name}")
    print(f"wrote {args.out}/paper_comparison.md and paper_comparison.json")
    return 0


def _cmd_tune(args: argparse.Namespace) -> int:
    from pathlib import Path

    from predcomp.errors import UsageError
    from predcomp.experiments.tuning import write_tuned
    from predcomp.scenario import load_scenarios

    out = Path(args.out)
    if out.suffix != ".toml":
        raise UsageError(f"--out {out}: the settings file must end in .toml")
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: folder {out.parent} does not exist")
    if args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    training = load_scenarios([args.training])
    written = write_tuned(out, training, args.training, args.workers, progress=print)
    for f in written:
        print(f"wrote {f}")
    return 0


#: Seeds of the default evaluation: three pairs per road type x context x controller cell,
#: the fewest a bootstrap interval and a signed-rank test are computed from.
EVALUATE_SEEDS = "1-3"


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from predcomp.control.settings import DEFAULT_SETTINGS_FILE
    from predcomp.errors import UsageError
    from predcomp.shipped import shipped_root
    from predcomp.experiments.evaluate import STACKS, check_stacks, train_models
    from predcomp.scenario import load_scenarios, with_settings

    if args.scenarios is None:  # ./scenarios, else the installed package's own
        args.scenarios = "scenarios" if Path("scenarios").is_dir() else str(shipped_root() / "scenarios")
    root, out = Path(args.scenarios), Path(args.out)
    road_scenarios = sorted(str(p) for p in root.glob("*.toml"))
    if not road_scenarios or not (root / "training").is_dir():
        raise UsageError(f"--scenarios {root}: expected road scenarios (*.toml) and a training/ folder")
    if args.tune and args.settings:
        raise UsageError("--tune and --settings: give one (--tune writes DIR/settings.toml and uses it)")
    if args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    stacks = [c.strip() for text in args.controllers or [",".join(STACKS)] for c in text.split(",") if c.strip()]
    check_stacks(stacks)
    out.mkdir(parents=True, exist_ok=True)
    settings = args.settings  # None: each scenario's (without a settings key: the shipped file)
    if args.tune:
        print("== predcomp tune", flush=True)
        code = main(["tune", "--out", str(out / "settings.toml"), "--training", str(root / "training"),
                     "--workers", str(args.workers)])
        if code:
            return code
        settings = str(out / "settings.toml")
    shown = settings or f"each scenario's, by default {DEFAULT_SETTINGS_FILE}"
    print(f"== train: the models of {', '.join(stacks)} (settings: {shown})", flush=True)
    training = [with_settings(sc, settings) for sc in load_scenarios([root / "training"])]
    models = train_models(stacks, training, out, progress=print)
    steps = [
        ["batch", *road_scenarios, "--out", str(out), "--controllers", ",".join(stacks),
         *[a for m in models for a in ("--model", str(m))], "--workers", str(args.workers),
         "--seeds", args.seeds, *(["--settings", settings] if settings else []),
         *(["--contexts", args.contexts] if args.contexts else [])],
        ["report", str(out)],
    ]
    for argv in steps:
        print(f"== predcomp {argv[0]}", flush=True)
        code = main(argv)
        if code:
            return code
    return 0


def _hidden(text: str) -> str:
    if text != "auto" and not (text.isdigit() and int(text) >= 1):
        raise argparse.ArgumentTypeError(f"must be a positive integer or 'auto', got {text!r}")
    return text


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


class ProgressLines:
    """Batch progress as plain lines on a stream that is not a terminal (CI logs): one
    after every `every` runs (10, or 10 % of the runs to do when that is fewer) and after
    the last, each with the count, the failures, the elapsed time and the last run."""

    def __init__(self, total: int, already: int, stream, every: int | None = None) -> None:
        import time

        self._clock = time.monotonic
        self._t0 = self._clock()
        self.total, self.already, self.stream = total, already, stream
        todo = max(total - already, 1)
        self.every = every if every is not None else max(1, min(10, -(-todo // 10)))

    def line(self, p) -> str:
        """The progress line for a `predcomp.experiments.batch.BatchProgress`."""
        finished = p.done + p.already_finished
        pct = 100.0 * finished / self.total if self.total else 100.0
        last = ""
        if p.last is not None:
            last = (f"; last: {p.last.scenario_name} {p.last.controller} {p.last.context} seed {p.last.seed}"
                    f" -> {p.last_status or 'no status'}")
        return (f"batch: {finished}/{self.total} runs ({pct:.0f} %), {p.done} of {p.total} this time, "
                f"{p.failed} failed, {self._clock() - self._t0:.0f} s{last}")

    def __call__(self, p) -> None:
        if p.done % self.every == 0 or p.done == p.total:
            print(self.line(p), file=self.stream, flush=True)


def _cmd_batch(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from predcomp.experiments.batch import run_batch
    from predcomp.experiments.batch_plan import parse_seeds, plan_batch
    from predcomp.experiments.batch_store import is_finished

    seeds = None
    if args.seeds:
        seeds = [s for text in args.seeds for s in parse_seeds(text)]
    plan = plan_batch(args.scenarios, args.controllers, args.contexts, seeds, models=args.model or (),
                      settings=args.settings)
    out = Path(args.out)
    done = sum(is_finished(out, r.run_id) for r in plan.runs)
    print(f"{len(plan.runs)} runs of {len(plan.inputs)} scenario file(s), {done} already finished; "
          f"{len(plan.skipped)} scenario x context combination(s) not applicable (skipped.csv)")
    bar = None
    reporter = None
    if args.no_progress:
        pass
    elif sys.stderr.isatty():
        bar = tqdm(total=len(plan.runs), initial=done, unit="run", dynamic_ncols=True, file=sys.stderr)

        def reporter(p) -> None:
            bar.update(1)
            bar.set_postfix_str(f"done {p.done + p.already_finished}, failed {p.failed}", refresh=False)
    else:  # CI logs: a line every few runs instead of a bar redrawn in place
        reporter = ProgressLines(len(plan.runs), done, sys.stderr)
    dask_log_level = logging.INFO if args.verbose else logging.WARNING
    try:
        result = run_batch(plan, out, executor=args.executor, workers=args.workers,
                           scheduler=args.scheduler, progress=reporter, dask_log_level=dask_log_level)
    finally:
        if bar is not None:
            bar.close()
    print(f"{result.total} runs: {result.ran} ran now, {result.already_finished} already finished, "
          f"{result.failed} failed, {result.not_completed - result.failed} ended early "
          f"(collision, off road, ...); {result.wall_s:.1f} s")
    print(f"wrote {result.metrics_csv} (and timing.csv, skipped.csv, batch.json, runs/<id>/)")
    return 1 if result.failed and args.strict else 0


def _cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from predcomp.experiments.report import write_report

    path = write_report(Path(args.dir))
    print(f"wrote {path} and {path.parent / 'figures'}/")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from predcomp.errors import UsageError
    from predcomp.experiments.bench import BenchSettings, format_table, run_bench
    from predcomp.experiments.results import write_atomic

    out = Path(args.out)
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: folder {out.parent} does not exist")
    settings = BenchSettings.quick() if args.quick else BenchSettings()
    result = run_bench(settings, progress=lambda msg: print(f"== {msg}", file=sys.stderr, flush=True))
    write_atomic(out, json.dumps(result, indent=2, allow_nan=False, default=str) + "\n")
    print(format_table(result))
    m = result["machine"]
    print(f"\n{m.get('cpu', m['machine'])}, {m['cpu_count']} cores, Python {m['python']}, "
          f"{'quick' if args.quick else 'full'} run in {result['wall_s']:.0f} s; wrote {out}")
    return 0


#: Names the help texts list, written out so `predcomp --help` imports nothing heavy;
#: `tests/test_readme_cli.py` checks them against the library's tables.
CONTROLLER_NAMES = ("mpc", "mpc-ideal", "pure-pursuit", "stanley", "mpc+elm", "mpc+bp", "mpc+linear",
                    "mpc+elm-model", "mpc+linear-model", "mpc+elm-residual", "mpc+oracle", "mpc+oracle-model",
                    "mpc-true", "mpc+elm-dynamics", "mpc+prbs", "mpc+elm-dynamics+prbs")
DEFAULT_CONTEXT_NAMES = ("free", "light", "dense", "lead_brake", "cut_in", "overtake", "evasive", "merge")
FEATURE_SET_NAMES = ("paper", "invariant")
EVALUATED_STACKS = ("mpc", "mpc-ideal", "mpc+elm", "mpc+elm-dynamics", "mpc-true", "pure-pursuit", "stanley")
SETTINGS_HELP = ("controller settings file (`predcomp tune` writes one; 'none': the built-in defaults; "
                 "default: the scenario's settings key, else the shipped settings/tuned.toml)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="predcomp",
        description="Learning-compensated MPC path tracking in SUMO co-simulation.",
    )
    parser.add_argument("--version", action="version", version=f"predcomp {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="debug logging (and Dask's INFO logs with --executor dask)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("validate", help="check scenario files (exit 2 on any problem)")
    p.add_argument("paths", nargs="+", metavar="FILE_OR_DIR", help="scenario .toml files or folders")
    p.set_defaults(handler=_cmd_validate)

    p = sub.add_parser("run", help="run scenarios in SUMO co-simulation, write trace.csv + metrics.json")
    p.add_argument("scenarios", nargs="+", metavar="SCENARIO", help="scenario .toml files or folders")
    p.add_argument("--controller", action="append", metavar="NAME",
                   help="controller stack (repeatable; default mpc): " + ", ".join(CONTROLLER_NAMES)
                        + ", or your own: module:factory or file.py:factory, optionally with (keyword=value, ...)")
    p.add_argument("--model", action="append", metavar="FILE",
                   help="estimator model file from `predcomp train`, or the elm-dynamics.npz "
                        "`predcomp reproduce` writes for mpc+elm-dynamics (repeatable, one per kind; "
                        "default: the scenario's [estimator] model_file)")
    p.add_argument("--seed", type=int, default=None, help="SUMO seed (default: the scenario's)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="results folder (several runs: one sub-folder each)")
    p.add_argument("--gui", action="store_true",
                   help="watch in sumo-gui (TraCI backend): real time, the view follows the ego, the "
                        "reference ahead (green), the MPC's predicted path (blue) and a compensated "
                        "stack's correction (orange / white) drawn; the window stays open at the end")
    p.add_argument("--gui-speed", type=float, default=None, metavar="X",
                   help="with --gui: playback speed, multiples of real time (default 1; inf = as fast as it draws)")
    p.add_argument("--gui-quit", action="store_true",
                   help="with --gui: close sumo-gui when the run ends (scripts)")
    p.add_argument("--gui-screenshot", metavar="DIR", default=None,
                   help="with --gui: save sumo-gui screenshots DIR/frame_<step>.png")
    p.add_argument("--gui-screenshot-period-s", type=float, default=1.0, metavar="S",
                   help="with --gui-screenshot: simulated time between screenshots, the first one this long "
                        "after the start (default 1 s)")
    p.add_argument("--backend", choices=("libsumo", "traci"), default=None,
                   help="SUMO backend (default libsumo; traci with --gui)")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 when a run ends early (collision, off road, divergence, ...)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into an --out folder that holds other files (default: refuse, unless it is "
                        "empty or an earlier `predcomp run` result)")
    p.add_argument("--settings", metavar="FILE", help=SETTINGS_HELP)
    p.set_defaults(handler=_cmd_run)

    p = sub.add_parser("batch", help="run scenario x context x controller x seed (and sweeps), "
                                     "resumable, in parallel; write metrics.csv",
                       description="Run scenario x context x controller x seed (and sweeps), resumable, "
                                   "in parallel; write DIR/metrics.csv (one row per run), timing.csv, "
                                   "skipped.csv, batch.json and runs/<id>/.",
                       epilog="metrics.csv status: the run's outcome (completed, collision, off_road, "
                              "lost_path, ...); error or worker_died for a run that raised or whose worker "
                              "process died (retried by a rerun); pending for a run not run yet (the batch "
                              "was interrupted or is still running: rerun the same command to resume). "
                              "Progress: a bar on a terminal, otherwise a line every 10 runs (or 10 %) on "
                              "stderr. Dask's logs are shown from WARNING up, from INFO with -v.")
    p.add_argument("scenarios", nargs="+", metavar="SCENARIO_OR_DIR", help="scenario .toml files or folders")
    p.add_argument("--out", required=True, metavar="DIR", help="results folder (rerun to resume)")
    p.add_argument("--controllers", action="append", metavar="A,B",
                   help="controller stacks (comma-separated, repeatable; default: mpc, mpc+elm or "
                        "mpc-ideal, pure-pursuit, stanley): " + ", ".join(CONTROLLER_NAMES)
                        + "; your own as module:factory(keyword=value, ...)")
    p.add_argument("--contexts", action="append", metavar="A,B",
                   help="traffic contexts (comma-separated, repeatable, compose with '+'; default: "
                        + ", ".join(DEFAULT_CONTEXT_NAMES) + "; 'scenario' = the file's own traffic)")
    p.add_argument("--seeds", action="append", metavar="1,2,5-7",
                   help="seeds of every run (default: each scenario's seed)")
    p.add_argument("--model", action="append", metavar="FILE",
                   help="estimator model file for the compensated controllers (repeatable, one per "
                        "kind; default: the scenario's [estimator] model_file)")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="worker processes, one SUMO each (default 1)")
    p.add_argument("--executor", choices=("local", "serial", "dask"), default="local",
                   help="local process pool (default), serial (this process) or dask")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="Dask scheduler address (default: a local cluster of --workers processes)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (terminal) or progress lines (stderr not a terminal)")
    p.add_argument("--strict", action="store_true", help="exit 1 when a run failed (raised, worker died)")
    p.add_argument("--settings", metavar="FILE", help=SETTINGS_HELP)
    p.set_defaults(handler=_cmd_batch)

    p = sub.add_parser("bench", help="measure controller, plant, loop, estimator and batch speed in one run; "
                                     "print a table, write JSON")
    p.add_argument("--out", required=True, metavar="FILE.json", help="results file (with machine and versions)")
    p.add_argument("--quick", action="store_true", help="a few seconds of each part (CI), rough figures")
    p.set_defaults(handler=_cmd_bench)

    p = sub.add_parser("report", help="write DIR/report.md and DIR/figures/*.png from a batch's CSVs")
    p.add_argument("dir", metavar="DIR", help="a batch results folder (with metrics.csv)")
    p.set_defaults(handler=_cmd_report)

    p = sub.add_parser("evaluate", help="the default evaluation: train every model the stacks need, batch "
                       "every road scenario x controller x traffic context with the shipped settings, report")
    p.add_argument("--out", required=True, metavar="DIR", help="results folder (resumable)")
    p.add_argument("--scenarios", default=None, metavar="DIR",
                   help="folder with the road scenarios (*.toml) and training/ (default: ./scenarios, else "
                        "the shipped ones)")
    p.add_argument("--workers", type=int, default=2, help="parallel SUMO processes (default 2)")
    p.add_argument("--seeds", default=EVALUATE_SEEDS, metavar="1,2,5-7",
                   help=f"seeds of every run (default {EVALUATE_SEEDS}: enough pairs per cell for a "
                        "confidence interval, and per road type for a paired test)")
    p.add_argument("--controllers", action="append", metavar="A,B",
                   help="controller stacks (comma-separated, repeatable; default: "
                        + ", ".join(EVALUATED_STACKS) + "); the models they need are trained first")
    p.add_argument("--contexts", metavar="A,B",
                   help="traffic contexts (default: batch's default contexts)")
    settings_group = p.add_mutually_exclusive_group()
    settings_group.add_argument("--settings", metavar="FILE", help=SETTINGS_HELP)
    settings_group.add_argument("--tune", action="store_true",
                                help="tune first on the training scenarios (`predcomp tune`, writes "
                                     "DIR/settings.toml) and run with those settings")
    p.set_defaults(handler=_cmd_evaluate)

    p = sub.add_parser("init", help="copy the shipped scenarios/ and sumo_nets/ into DIR (a working copy)")
    p.add_argument("dir", metavar="DIR", help="folder to write (created if missing)")
    p.add_argument("--force", action="store_true", help="write over DIR/scenarios and DIR/sumo_nets")
    p.set_defaults(handler=_cmd_init)

    p = sub.add_parser("nets", help="build or regenerate the SUMO road networks")
    nets_sub = p.add_subparsers(dest="nets_command", required=True, metavar="ACTION")
    q = nets_sub.add_parser("build", help="run netconvert on every network folder (or --check them)")
    q.add_argument("dir", nargs="?", default="sumo_nets", metavar="DIR", help="networks root (default: ./sumo_nets)")
    q.add_argument("--check", action="store_true", help="compare committed nets with a fresh build; exit 1 on differences")
    q.set_defaults(handler=_cmd_nets_build)
    q = nets_sub.add_parser("generate", help="rewrite the plain-XML sources from predcomp.road.netgen")
    q.add_argument("dir", nargs="?", default="sumo_nets", metavar="DIR", help="networks root (default: ./sumo_nets)")
    q.set_defaults(handler=_cmd_nets_generate)

    p = sub.add_parser("vehicle", help="list the vehicle presets, show a preset or vehicle file")
    veh_sub = p.add_subparsers(dest="vehicle_command", required=True, metavar="ACTION")
    q = veh_sub.add_parser("list", help="name the presets")
    q.set_defaults(handler=_cmd_vehicle_list)
    q = veh_sub.add_parser("show", help="print a preset's or vehicle file's parameters and derived linear model")
    q.add_argument("name", metavar="NAME_OR_FILE", help="a preset name or a vehicle .toml file")
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(handler=_cmd_vehicle_show)
    q = veh_sub.add_parser("validate", help="handling figures (ISO 4138 / 7401, sine sweep, peak slip) beside "
                           "the class's typical ranges; every preset when NAME is left out")
    q.add_argument("name", nargs="?", metavar="NAME_OR_FILE", help="preset name or vehicle .toml file")
    fmt = q.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true", help="print JSON")
    fmt.add_argument("--markdown", action="store_true", help="print one Markdown table (the README's)")
    q.add_argument("--strict", action="store_true", help="exit 1 if a figure lies outside its range")
    q.set_defaults(handler=_cmd_vehicle_validate)

    p = sub.add_parser("maneuver", help="run an open-loop handling manoeuvre on the plant, write CSV")
    p.add_argument("kind", choices=("step-steer", "sine-steer", "constant-radius", "ramp-steer"))
    p.add_argument("--vehicle", metavar="NAME_OR_FILE",
                   help="preset name or vehicle .toml file (default: the one `predcomp vehicle list` marks)")
    p.add_argument("--speed-mps", type=float, required=True, help="speed (constant-radius: final speed)")
    p.add_argument("--mu", type=float, default=1.0, help="road friction coefficient (default 1.0)")
    p.add_argument("--steer-deg", type=float, help="road-wheel amplitude / ramp end, deg (default 1 / 20)")
    p.add_argument("--duration-s", type=float, help="step-steer run length, s (default 5)")
    p.add_argument("--freq-hz", type=float, help="sine-steer frequency, Hz (default 0.5)")
    p.add_argument("--steer-rate-degps", type=float, help="ramp-steer road-wheel rate, deg/s (default 2)")
    p.add_argument("--radius-m", type=float, help="constant-radius circle radius, m (default 40)")
    p.add_argument("--dt-s", type=float, default=0.01, help="sample / control step, s (default 0.01)")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="output CSV")
    p.set_defaults(handler=_cmd_maneuver)

    p = sub.add_parser("collect", help="run scenarios (mismatched MPC alone) and write estimator training data")
    p.add_argument("scenarios", nargs="+", metavar="SCENARIO", help="scenario .toml files or folders")
    p.add_argument("--out", required=True, metavar="DATA.csv", help="output table, one row per control step")
    p.add_argument("--controller", default="mpc", help="controller stack (default mpc)")
    p.add_argument("--seed", type=int, default=None, help="SUMO seed (default: each scenario's)")
    p.add_argument("--settings", metavar="FILE", help=SETTINGS_HELP)
    p.set_defaults(handler=_cmd_collect)

    p = sub.add_parser("train", help="fit ELM (and BP, linear baselines) on collected data; compare them")
    p.add_argument("data", metavar="DATA.csv", help="table written by `predcomp collect`")
    p.add_argument("--out", required=True, metavar="MODEL.npz",
                   help="ELM model file (BP and linear go beside it: <stem>-bp.npz, <stem>-linear.npz)")
    p.add_argument("--features", choices=FEATURE_SET_NAMES, default="paper",
                   help="feature set (default paper): " + ", ".join(FEATURE_SET_NAMES))
    p.add_argument("--hidden", type=_hidden, default="auto", metavar="N",
                   help="hidden nodes, or 'auto' to choose on validation (default auto; the paper: 55)")
    p.add_argument("--C", type=_positive, nargs="+", metavar="C",
                   help="ELM regularisation values to choose from on validation (default 1e-2 .. 1e7)")
    p.add_argument("--seed", type=int, default=0, help="seed of splits, hidden layer, BP (default 0)")
    p.set_defaults(handler=_cmd_train)

    p = sub.add_parser("reproduce", help="the paper's chain: collect, train, closed-loop DLC tests, comparison")
    p.add_argument("--out", required=True, metavar="DIR", help="results folder")
    p.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    p.add_argument("--no-figures", action="store_true", help="skip the matplotlib figures")
    p.add_argument("--runs", type=int, default=10, help="perturbed runs per test condition (default 10)")
    p.add_argument("--workers", type=int, default=2, help="parallel processes for the perturbed runs (default 2)")
    p.add_argument("--no-tuning", action="store_true",
                   help="keep the scenarios' MPC weights and the default compensator gains (no baseline tuning)")
    p.add_argument("--settings", metavar="FILE",
                   help="take the MPC and compensation settings from this file instead of tuning")
    p.set_defaults(handler=_cmd_reproduce)

    p = sub.add_parser("tune", help="choose the MPC's weights and the compensation on the training scenarios; "
                                    "write a settings file")
    p.add_argument("--out", required=True, metavar="FILE.toml",
                   help="settings file (the tuning tables go beside it: <stem>-mpc_tuning.csv, "
                        "<stem>-compensation_tuning.csv)")
    p.add_argument("--training", default="scenarios/training", metavar="DIR",
                   help="training scenarios (default scenarios/training)")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    p.set_defaults(handler=_cmd_tune)

    return parser


#: Thread-count variables of the BLAS / OpenMP libraries numpy, scipy, OSQP and numba load.
BLAS_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def main(argv: Sequence[str] | None = None) -> int:
    # One BLAS thread per process, set before any library loads (worker processes inherit
    # it): the controller's matrices are tiny, and extra threads would only compete with
    # the batch workers for the cores. A value the user set is kept.
    for var in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(var, "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    handler: Handler = args.handler
    try:
        return handler(args)
    except PredcompError as exc:
        print(str(exc), file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `predcomp vehicle show X | head`: the reader left
        sys.stderr.close()
        return 0
    except OSError as exc:
        if exc.filename is None:
            raise  # not about a path the user gave: a bug
        # the OS refused a path (a name too long, no permission, a full disk): the user's to fix
        print(f"{exc.filename}: {exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
