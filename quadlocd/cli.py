"""The ``quadlocd`` command line: argument parsing and exit codes, nothing else.

Exit codes: 0 success, 1 runtime failure, 2 bad usage, bad config or unreadable input.
Errors that are the user's (config, input files) print one line and never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from quadlocd.core.errors import ConfigError, InputError, QuadlocdError

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2

Handler = Callable[[argparse.Namespace], int]
STRATEGIES = ("ahrs-ins", "flow-raw", "vel-raw", "vel-cali", "vel-cali-qc", "full")


def _cmd_check_config(args: argparse.Namespace) -> int:
    from quadlocd.config import load_config

    load_config(args.file)
    print(f"{args.file}: OK")
    return EXIT_OK


def _cmd_run(args: argparse.Namespace) -> int:
    import asyncio
    import os

    from quadlocd.config import load_config
    from quadlocd.daemon import SIM_CLOCK_ENV
    from quadlocd.daemon import main as daemon_main
    from quadlocd.logsetup import setup_logging

    cfg = load_config(args.config)
    setup_logging(cfg.logging.level, cfg.logging.format)
    return asyncio.run(daemon_main(cfg, os.environ.get(SIM_CLOCK_ENV)))


def _cmd_doctor(args: argparse.Namespace) -> int:
    import asyncio

    from quadlocd.config import load_config
    from quadlocd.doctor.command import run_doctor
    from quadlocd.logsetup import setup_logging

    cfg = load_config(args.config)
    setup_logging("error", cfg.logging.format)  # stdout is the report; the link's own log lines are not
    return asyncio.run(run_doctor(cfg, args.duration, args.fc_serial, args.fix, args.json))


def _cmd_demo(args: argparse.Namespace) -> int:
    import asyncio

    from quadlocd.demo import run_demo

    return asyncio.run(run_demo(args.duration, args.speedup, args.out, args.seed, args.scenario))


def _cmd_simulate(args: argparse.Namespace) -> int:
    from quadlocd.sim.simulate import run_simulate

    return run_simulate(
        scenario=args.scenario,
        seed=args.seed,
        out=args.out,
        truth=args.truth,
        config_out=args.config_out,
        quiet=args.quiet,
    )


def _cmd_replay(args: argparse.Namespace) -> int:
    from quadlocd.replay import outage_schedule, print_summary, run_replay

    summary = run_replay(args.recording, args.config, args.out, args.strategy,
                         outage_schedule(args.outage_length, args.outage_period, args.outage_start), args.progress)
    print_summary(summary, args.json)
    return EXIT_OK


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from quadlocd.evaluation.evaluate_cmd import run_evaluate

    return run_evaluate(args.truth, args.estimate, args.only_outages, args.json, args.plots)


def _cmd_benchmark_paper(args: argparse.Namespace) -> int:
    from quadlocd.evaluation.benchmark import run_benchmark_command

    return run_benchmark_command(args.flights, args.seed, args.json, args.plots, args.report, args.keep,
                                 args.workers, args.quiet)


def _cmd_calibrate_flow(args: argparse.Namespace) -> int:
    from quadlocd.calibrate import run_calibrate_flow

    return run_calibrate_flow(args.recording, args.config, args.write)


def _cmd_calibrate_mag(args: argparse.Namespace) -> int:
    from quadlocd.calibrate import run_calibrate_mag

    return run_calibrate_mag(args.recording, args.config, args.write, args.allow_2d)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="quadlocd",
        description="Indoor quadrotor localization: IMU, magnetometer, barometer, mass flow and ultrasonic "
        "beacons fused for ArduPilot (see README.md).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("run", help="the daemon: live fusion from the configured devices to the flight controller")
    p.add_argument("--config", required=True, help="TOML config file (see configs/default.toml)")
    p.set_defaults(handler=_cmd_run)

    p = sub.add_parser("doctor", help="check the flight controller's set-up for quadlocd (parameters, streams, "
                       "origin, time, external navigation); exit 1 if a check fails")
    p.add_argument("--config", required=True, help="TOML config file: its [mavlink] link is the one checked")
    p.add_argument("--duration", type=float, default=15.0, metavar="S",
                   help="seconds to observe the streams, after reading the parameters (15)")
    p.add_argument("--fc-serial", type=int, metavar="N",
                   help="the FC's SERIALn this link is on (2 for TELEM2), for the SERIALn_* checks")
    p.add_argument("--fix", action="store_true",
                   help="set the wrong parameters (PARAM_SET, each confirmed); nothing is changed without it")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object on stdout")
    p.set_defaults(handler=_cmd_doctor)

    p = sub.add_parser("demo", help="the daemon against the built-in simulated vehicle, with an accuracy summary")
    p.add_argument("--duration", type=float, default=120.0, metavar="S", help="seconds of flight (120)")
    p.add_argument("--speedup", type=float, default=4.0, metavar="X", help="simulated seconds per wall second (4)")
    p.add_argument("--out", metavar="DIR", help="write the recording, truth, estimate and plots into DIR")
    p.add_argument("--seed", type=int, default=1, help="random seed of the simulated flight (1)")
    p.add_argument("--scenario", default="demo", help="built-in scenario name or scenario TOML file (demo)")
    p.set_defaults(handler=_cmd_demo)

    p = sub.add_parser("check-config", help="validate a config file; exit 2 if it is invalid")
    p.add_argument("file", help="TOML config file")
    p.set_defaults(handler=_cmd_check_config)

    p = sub.add_parser("simulate", help="write a simulated flight: recording, truth and config")
    p.add_argument("--scenario", required=True, help="built-in scenario name or a scenario TOML file")
    p.add_argument("--seed", type=int, default=1, help="random seed (same seed, same bytes)")
    p.add_argument("--out", required=True, help="recording to write (.tlog)")
    p.add_argument("--truth", required=True, help="ground-truth CSV to write")
    p.add_argument("--config-out", help="write the config describing the simulated installation")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(handler=_cmd_simulate)

    p = sub.add_parser("replay", help="run the daemon's pipeline over a recording; write the estimate CSV")
    p.add_argument("recording", help="recording (.tlog)")
    p.add_argument("--config", required=True, help="TOML config of the installation")
    p.add_argument("--out", required=True, help="estimate CSV to write")
    p.add_argument("--strategy", choices=STRATEGIES, help="velocity strategy (default: the config's, 'full')")
    p.add_argument("--outage-length", type=float, metavar="S", help="withhold ultrasonic data for S seconds...")
    p.add_argument("--outage-period", type=float, metavar="S", help="...every S seconds (default length + 30)")
    p.add_argument("--outage-start", type=float, metavar="S", help="...from S seconds after the first estimate (60)")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="show progress on stderr (default: on a terminal)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.set_defaults(handler=_cmd_replay)

    p = sub.add_parser("evaluate", help="error statistics of an estimate CSV against a truth/reference CSV")
    p.add_argument("--truth", required=True, help="truth or reference trajectory CSV")
    p.add_argument("--estimate", required=True, help="estimate CSV (quadlocd replay --out)")
    p.add_argument("--only-outages", action="store_true", help="statistics over rows with in_outage = 1 only")
    p.add_argument("--json", action="store_true", help="print the statistics as one JSON object on stdout")
    p.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR (needs quadlocd[plots])")
    p.set_defaults(handler=_cmd_evaluate)

    p = sub.add_parser("benchmark", help="reproduce the paper's accuracy results on simulated flights")
    bench = p.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    p = bench.add_parser("paper", help="Table 2 (dead-reckoning strategies) and Figure 13 (ultrasonic outages)")
    p.add_argument("--flights", type=int, default=4, metavar="N",
                   help="test flights, the paper-* scenarios in turn (4)")
    p.add_argument("--seed", type=int, default=1, metavar="N",
                   help="training flight seed; test flight k uses seed + k (1)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object on stdout")
    p.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR (needs quadlocd[plots])")
    p.add_argument("--report", metavar="FILE", help="write a Markdown report (links the --plots figures)")
    p.add_argument("--keep", metavar="DIR", help="keep the recordings, truths, configs and estimates in DIR")
    p.add_argument("--workers", type=int, default=2, metavar="N", help="worker processes (2)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(handler=_cmd_benchmark_paper)

    p = sub.add_parser("calibrate", help="estimate a sensor calibration from a recording; print it as config TOML")
    cal = p.add_subparsers(dest="sensor", required=True, metavar="SENSOR")
    p = cal.add_parser("flow", help="mass-flow bias and scale factor ([flow] bias_mps, scale_factor)")
    p.add_argument("recording", help="recording (.tlog) of forward flights at several speeds, ultrasonic-aided")
    p.add_argument("--config", required=True, help="TOML config of the installation")
    p.add_argument("--write", action="store_true", help="also update those keys in the config file in place")
    p.set_defaults(handler=_cmd_calibrate_flow)
    p = cal.add_parser("mag", help="magnetometer hard and soft iron ([mag] hard_iron_ut, soft_iron)")
    p.add_argument("recording", help="recording (.tlog) turning the vehicle through all orientations")
    p.add_argument("--config", required=True, help="TOML config of the installation")
    p.add_argument("--write", action="store_true", help="also update those keys in the config file in place")
    p.add_argument("--allow-2d", action="store_true",
                   help="accept a horizontal-only fit when the vehicle only yawed (heading of level flight only)")
    p.set_defaults(handler=_cmd_calibrate_mag)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Handler = args.handler
    try:
        return handler(args)
    except (ConfigError, InputError) as exc:
        print(f"quadlocd {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except QuadlocdError as exc:
        print(f"quadlocd {args.command}: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        return EXIT_FAILURE
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): not an error of ours
        sys.stderr.close()
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
