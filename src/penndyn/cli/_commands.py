"""Sub-commands of ``penndyn``; each handler takes parsed arguments and returns a status."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from penndyn import pipeline, robots, sim
from penndyn.cli import _embedded, _learn, _search
from penndyn.cli._args import Parser, count, output_file, positive, real, real_or_auto
from penndyn.data import (
    DEFAULT_CUTOFF_FRACTION,
    DEFAULT_GAP_STEPS,
    DEFAULT_ORDER,
    DERIVATIVES,
    STAMPS,
    Dataset,
    Preprocessing,
    describe_tolerances,
    diagnose,
    parse_scale,
    plot_diagnosis,
    preprocess,
    read_bag,
    read_csv,
    static_tolerances,
)
from penndyn.errors import DataError, PenndynError


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="penndyn",
        description="Physics-embedded neural networks for robot dynamics.",
    )
    sub = parser.add_subparsers(title="commands", metavar="COMMAND")

    p = sub.add_parser("run", help="the main job: simulate, train TS-PENN, evaluate, report")
    run_defaults = pipeline.RunSettings()  # the library's defaults, not retyped here
    p.add_argument("--robot", default=run_defaults.robot, help="preset, real arm or URDF")
    p.add_argument("--seconds", type=positive(1e6), default=run_defaults.seconds,
                   help="seconds per trajectory")
    p.add_argument("--trajectories", type=count(1), default=run_defaults.trajectories)
    p.add_argument("--rate", type=positive(1e6), default=run_defaults.rate,
                   help="sample rate (Hz)")
    p.add_argument("--epochs", type=count(1), default=run_defaults.epochs,
                   help="training epochs per step")
    p.add_argument("--eval-seconds", type=positive(1e6), default=run_defaults.eval_seconds,
                   help="unseen motion (s)")
    p.add_argument("--seed", type=count(0), default=run_defaults.seed)
    p.add_argument("--out", type=Path, default=Path("penndyn-run"), help="report folder")
    p.add_argument("--force", action="store_true", help="replace an earlier run in --out "
                   "(after the new one is done; a folder penndyn did not write is never "
                   "changed)")
    p.add_argument("--json", type=output_file, metavar="FILE", help="also write the figures here")
    p.set_defaults(handler=_learn.cmd_run)

    p = sub.add_parser("robots", help="list the robots with the magnitudes of H and g")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--samples", type=count(1), default=2000, help="joint positions averaged over")
    p.set_defaults(handler=cmd_robots)

    p = sub.add_parser("simulate", help="simulate a robot under computed-torque control")
    _simulation_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="output data set (.npz)")
    p.add_argument("--json", type=output_file, metavar="FILE", help="also write the summary here")
    p.set_defaults(handler=cmd_simulate)

    data = sub.add_parser("data", help="inspect and import data sets")
    dsub = data.add_subparsers(title="data commands", metavar="COMMAND")
    p = dsub.add_parser("info", help="summarise a data set (.npz) and say what training "
                        "will make of it")
    p.add_argument("file", type=Path)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--robot", help="preset, real arm or URDF: compare the range covered with "
                   "its joint limits (default: the data set's robot, if known)")
    p.add_argument("--plot", type=Path, metavar="PNG", help="write the diagnostics as a PNG")
    p.add_argument("--speed-tol", type=real_or_auto(0), default="auto",
                   help="static threshold on |qd| (rad/s); auto (as penndyn train): from the "
                   "log's noise, at least 0.001")
    p.add_argument("--accel-tol", type=real_or_auto(0), default="auto",
                   help="static threshold on |qdd| (rad/s^2); auto: from the log's noise, at "
                   "least 0.01")
    p.add_argument("--min-static", type=count(1), default=100,
                   help="static samples TS-PENN needs in its training split")
    p.set_defaults(handler=cmd_data_info)
    p = dsub.add_parser(
        "import", help="import a log of a real robot: a ROS bag (ROS 1, ROS 2 sqlite3 or "
        "MCAP) or a CSV file")
    p.add_argument("file", type=Path,
                   help="a .bag, a ROS 2 bag folder, .mcap, .db3, .csv or .csv.gz")
    p.add_argument("--out", type=Path, required=True, help="output data set (.npz)")
    bag = p.add_argument_group("bags")
    bag.add_argument("--topic", default="/joint_states",
                     help="the sensor_msgs/JointState topic (default /joint_states)")
    bag.add_argument("--joints", help="joint names in the model's order, comma-separated "
                     "(default: the URDF's actuated joints)")
    bag.add_argument("--urdf", help="a URDF or robot name: the joints' names and order")
    bag.add_argument("--stamps", choices=STAMPS, default="header",
                     help="time from the message header or from the bag's record time")
    bag.add_argument("--torque-topic", help="torques from this topic instead of the "
                     "messages' effort: a JointState or a Float64MultiArray in --joints order")
    bag.add_argument("--drop-nonfinite", action="store_true",
                     help="leave out (and count) the messages with NaN or inf in a value "
                     "used; by default such a bag is refused")
    bag.add_argument("--torque-scale", metavar="FACTOR",
                     help="factor (or one per joint) from the torque topic's values to N m")
    bag.add_argument("--max-gap", type=positive(1e6), metavar="S",
                     help="a longer step splits the log into trajectories (default "
                     f"{DEFAULT_GAP_STEPS:g} median steps)")
    bag.add_argument("--scale", action="append", default=[], metavar="SIGNAL=UNIT",
                     help="q=deg, qd=deg, tau=0.12 or tau=k1,k2,...: to rad, rad/s, N m")
    bag.add_argument("--cutoff", action="append", default=[], metavar="SIGNAL=HZ",
                     help="a zero-phase low-pass on one signal (q, qd, tau): its cut-off "
                     f"in Hz, or 'auto' for {DEFAULT_CUTOFF_FRACTION:g} x rate; signals not "
                     "named are not filtered (the default: the derivatives' window is chosen "
                     "from the log's noise; see docs/data.md)")
    bag.add_argument("--no-filter", action="store_true",
                     help="filter no signal (the default; refuses --cutoff)")
    bag.add_argument("--derive", choices=("auto", "always"), default="auto",
                     help="auto: a logged qd is kept and qdd is its derivative; always: qd "
                     "and qdd from q")
    bag.add_argument("--derivative", choices=DERIVATIVES, default="savgol",
                     help="Savitzky-Golay, or central differences of the filtered signal")
    csv_args = p.add_argument_group("CSV files")
    csv_args.add_argument("--robot-dof", type=count(1, 64), help="number of joints (CSV)")
    csv_args.add_argument("--robot", help="check the DoF against this robot (CSV)")
    csv_args.add_argument(
        "--map", action="append", default=[], metavar="FIELD=PATTERN",
        help="column pattern per field, {i} is the joint number, e.g. q=pos_{i}, t=time",
    )
    csv_args.add_argument("--index-base", type=count(0), default=1,
                          help="number of the first joint")
    csv_args.add_argument("--resample", action="store_true",
                          help="put the log on a uniform grid as a bag is (--rate, --max-gap, "
                          "--cutoff, --scale, --derive apply): for jittered time stamps")
    p.add_argument("--rate", type=positive(1e6),
                   help="bags: the grid's rate in Hz (default the log's); CSV: the rate when "
                   "there is no time column")
    p.add_argument("--savgol-window", type=_window, default="auto", metavar="N|auto",
                   help="Savitzky-Golay window for derived qd and qdd: odd samples, or auto "
                   "(default: per joint, from the log's noise)")
    p.add_argument("--savgol-order", type=count(0), default=DEFAULT_ORDER,
                   help=f"the Savitzky-Golay fit's polynomial order (default {DEFAULT_ORDER})")
    p.set_defaults(handler=cmd_data_import)
    _learn.add_parsers(sub)
    _embedded.add_parsers(sub)
    _search.add_parsers(sub)
    return parser


def _simulation_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=robots.DEFAULT_ROBOT, help="preset, real arm or URDF")
    p.add_argument("--seconds", type=positive(1e6), default=20.0, help="seconds per trajectory")
    p.add_argument("--rate", type=positive(1e6), default=1000.0, help="sample rate (Hz)")
    p.add_argument("--trajectories", type=count(1), default=1)
    p.add_argument("--kind", default="mixed", choices=["mixed", "sinusoid", "via"])
    p.add_argument("--hold", type=real(0, 1e6), default=1.0, help="via points: seconds at rest")
    p.add_argument("--move", type=positive(1e6), default=1.5, help="via points: seconds per move")
    p.add_argument("--via-step", type=positive(), help="via points as a random walk with steps "
                   "of at most this (rad): short moves, many static poses")
    p.add_argument(
        "--friction", metavar="SPEC",
        help="the joints' friction: viscous beta (N m s/rad), one value or per joint "
        "('2.5,2.5,1.5'), or KEY=VALUES items: 'viscous=2.5 coulomb=0.4 stribeck=0.2 "
        "vc=0.01 vs=0.1' (Coulomb and Stribeck in N m, speeds in rad/s; "
        "coulomb_negative=... for an asymmetric law)")
    p.add_argument(
        "--noise", default="", metavar="KEY=STD,...",
        help="Gaussian measurement noise, e.g. q=1e-4,qd=1e-3,qdd=0.05,tau_m=0.01 (SI units)",
    )
    p.add_argument("--kp", type=real(0, 1e8), default=sim.Gains.kp, help="PD gain kp (1/s^2)")
    p.add_argument("--kd", type=real(0, 1e5), default=sim.Gains.kd, help="PD gain kd (1/s)")
    p.add_argument("--rtol", type=positive(0.1), default=1e-3, help="RK45 relative tolerance")
    p.add_argument("--atol", type=positive(1.0), default=1e-6, help="RK45 absolute tolerance")
    p.add_argument("--seed", type=count(0), default=0)


def _floats(text: str, what: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise DataError(f"{what} must be numbers separated by commas, got {text!r}") from None
    return values


def _noise(text: str) -> sim.Noise:
    if not text:
        return sim.Noise()
    values: dict[str, float] = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        if not sep or key.strip() not in ("q", "qd", "qdd", "tau_m"):
            raise DataError(
                f"--noise takes q=, qd=, qdd=, tau_m= standard deviations, got {item!r}"
            )
        values[key.strip()] = float(_floats(value, "--noise")[0])
    if any(v < 0 for v in values.values()):
        raise DataError("--noise standard deviations must be >= 0")
    return sim.Noise(**values)


def _simulate_from_args(args: argparse.Namespace, progress: bool) -> Dataset:
    robot = robots.load(args.robot, args.friction)
    refs = sim.random_trajectories(robot, args.trajectories, args.seconds, args.kind, args.seed,
                                   hold=args.hold, move=args.move, step=args.via_step)
    return sim.simulate(
        robot, refs, args.seconds, args.rate, gains=sim.Gains(args.kp, args.kd),
        noise=_noise(args.noise), rtol=args.rtol, atol=args.atol, seed=args.seed,
        progress=progress,
    )


# -- handlers ---------------------------------------------------------------------------
def cmd_robots(args: argparse.Namespace) -> int:
    names = list(robots.PRESETS)
    if robots.real_robots_available():
        names += list(robots.REAL_ROBOTS)
    rows = []
    for name in names:
        robot = robots.load(name)
        mag = robots.magnitudes(robot, samples=args.samples)
        target = robots.TABLE1_MAGNITUDES.get(name)
        rows.append({
            "name": name,
            "dof": robot.dof,
            "mean_abs_H": mag.mass_matrix,
            "mean_abs_g": mag.gravity,
            "table1_magnitude": target,
            "ratio_to_table1": None if target is None else mag.mass_matrix / target,
            "friction": robot.friction_coefficients.tolist(),
            "friction_law": robot.friction_law.to_dict(),
            "description": robot.description,
        })
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'robot':<15} {'dof':>3} {'mean|H| kg m^2':>15} {'mean|g| N m':>12} "
          f"{'Table I':>8}  description")
    for r in rows:
        target = "" if r["table1_magnitude"] is None else f"{r['table1_magnitude']:g}"
        print(f"{r['name']:<15} {r['dof']:>3} {r['mean_abs_H']:>15.4g} {r['mean_abs_g']:>12.4g} "
              f"{target:>8}  {r['description']}")
    if not robots.real_robots_available():
        print("(panda, ur5: pip install 'penndyn[robots]')")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    data = _simulate_from_args(args, _learn.progress())
    data.save(args.out)
    summary = data.summary()
    _print_summary(summary, args.out)
    _learn.write_json(args.json, summary)
    return 0


def cmd_data_info(args: argparse.Namespace) -> int:
    data = Dataset.load(args.file)
    name = args.robot or data.metadata.get("robot")
    lower = upper = None
    if name:
        try:
            robot = robots.load(name)
        except PenndynError:
            if args.robot:
                raise
            robot = None  # a robot named in the data that this machine does not know
        if robot is not None:
            if robot.dof != data.dof:
                raise DataError(f"{name} has {robot.dof} joints, the data set {data.dof}")
            lower, upper = robot.lower_limits, robot.upper_limits
    chosen = static_tolerances(data)
    speed_tol = chosen["speed_tol"] if args.speed_tol == "auto" else args.speed_tol
    accel_tol = chosen["accel_tol"] if args.accel_tol == "auto" else args.accel_tol
    report = diagnose(data, lower, upper, speed_tol, accel_tol, args.min_static)
    report["static"]["chosen"] = (describe_tolerances(chosen)
                                  if "auto" in (args.speed_tol, args.accel_tol) else "given")
    summary = {**data.summary(speed_tol, accel_tol), "metadata": data.metadata,
               "diagnosis": report}
    if args.plot:
        plot_diagnosis(data, report, args.plot)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    _print_summary(summary, args.file)
    _print_diagnosis(report)
    if args.plot:
        print(f"  plot: {args.plot}")
    return 0


def _print_diagnosis(report: dict[str, Any]) -> None:
    jitter = report["step_jitter_relative"]
    rate = report["rate_hz"]
    print(f"  rate {rate:.4g} Hz, step jitter {100 * jitter:.2g} % (std/median)"
          if rate else "  rate: one sample per trajectory")
    if report.get("raw_step_jitter_s") is not None:
        print(f"  the log before resampling: step jitter {1e3 * report['raw_step_jitter_s']:.3g} "
              "ms (std)")
    if report.get("gaps") is not None:
        longest = report.get("longest_gap_s")
        print(f"  gaps in the log: {report['gaps']}"
              + (f", longest {longest:.3g} s" if longest else ""))
    print("  range covered (rad), share of the limits:")
    for j, joint in enumerate(report["joints"]):
        print(f"    joint {j + 1}: {joint['q_min']:+.3f} .. {joint['q_max']:+.3f}  "
              f"{100 * joint['coverage']:5.1f} %")
    print("  qdd noise (estimated std / RMS): "
          + "  ".join(f"{100 * v:.2g} %" for v in report["qdd_noise_relative"]))
    static = report["static"]
    print(f"  static samples {static['samples']} at {static['poses']} distinct poses (to 0.01 "
          f"rad; g is learnt from the poses), TS-PENN needs about {static['needed']} samples")
    if static.get("chosen") not in (None, "given"):
        print(f"    {static['chosen']}")
    for warning in report["warnings"]:
        print(f"  warning: {warning}")
    if not report["warnings"]:
        print("  no warnings")


def cmd_data_import(args: argparse.Namespace) -> int:
    if args.file.name.lower().endswith((".csv", ".csv.gz")):  # read_csv opens both
        data = _import_csv(args)
    else:
        data = _import_bag(args)
    data.save(args.out)
    _print_summary(data.summary(), args.out)
    counts = data.metadata.get("import", {}).get("counts")
    if counts:
        plain = {k: v for k, v in counts.items() if not isinstance(v, dict)}
        print("  messages: " + ", ".join(f"{k.replace('_', ' ')} {v}"
                                          for k, v in plain.items()))
        held = {k: v for k, v in (counts.get("held_repeats") or {}).items() if v}
        if held:
            print("  sampled and held: " + ", ".join(f"{k} {v} repeated rows" for k, v in
                                                     held.items())
                  + " left out" + ("" if "q" not in held or getattr(args, "rate", None)
                                   else f"; the grid at the sensor's "
                                        f"{data.metadata['rate_hz']:g} Hz"))
    cutoffs = (data.metadata.get("import", {}).get("filter") or {}).get("cutoff_hz")
    if cutoffs is not None:
        chosen = [f"{k} at {v:g} Hz" for k, v in cutoffs.items() if v]
        print("  low-pass: " + (", ".join(chosen) if chosen else "none (the default)"))
    derived = data.metadata.get("import", {}).get("derived") or data.metadata.get("derived")
    for name, record in (derived or {}).items():
        print(f"  {name}: {_derived_line(record)}")
    return 0


def _derived_line(record: Any) -> str:
    """How one derived signal was made, in a line (a list: one record per rate)."""
    if isinstance(record, list):
        return "; ".join(f"{r['rate_hz']:g} Hz: {_derived_line(r)}" for r in record)
    if record.get("method") != "savgol":
        return f"{record.get('method')}" + (f" of {record['from']}" if "from" in record
                                            else "")
    windows = record["window"] if isinstance(record["window"], list) else [record["window"]]
    noise = record.get("noise_std")
    return (f"Savitzky-Golay of {record.get('from', 'q')}, order {record['order']}, window "
            f"{' '.join(map(str, windows))} samples ({record.get('window_choice', 'fixed')})"
            + ("" if noise is None else
               "; noise left about " + " ".join(f"{v:.2g}" for v in noise)))


def _import_csv(args: argparse.Namespace) -> Dataset:
    if args.robot_dof is None:
        raise DataError("a CSV log needs --robot-dof (the number of joints)")
    columns = {}
    for item in args.map:
        key, sep, pattern = item.partition("=")
        if not sep:
            raise DataError(f"--map takes FIELD=PATTERN, got {item!r}")
        columns[key.strip()] = pattern.strip()
    meta: dict[str, Any] = {}
    if args.robot:
        robot = robots.load(args.robot)
        if robot.dof != args.robot_dof:
            raise DataError(
                f"--robot-dof {args.robot_dof} does not match robot {robot.name!r} "
                f"with {robot.dof} joints"
            )
        meta["robot"] = robot.name
    prep = (_preprocessing(args, args.robot_dof, _pairs(args.scale, "--scale"))
            if args.resample else None)
    return read_csv(
        args.file, args.robot_dof, columns, args.index_base,
        None if args.resample else args.rate, args.savgol_window, args.savgol_order,
        metadata=meta, preprocessing=prep,
    )


def _pairs(items: list[str], flag: str) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise DataError(f"{flag} takes SIGNAL=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def _import_bag(args: argparse.Namespace) -> Dataset:
    meta: dict[str, Any] = {}
    if args.joints:
        joints = [j.strip() for j in args.joints.split(",") if j.strip()]
        if args.urdf:
            robot = robots.load(args.urdf)
            if robot.dof != len(joints):
                raise DataError(f"--joints names {len(joints)} joints; {robot.name} has "
                                f"{robot.dof}")
            meta["robot"] = robot.name
    elif args.urdf:
        robot = robots.load(args.urdf)
        joints = robot.joint_names
        meta["robot"] = robot.name
    else:
        raise DataError("name the joints (--joints j1,j2,...) or give the URDF (--urdf)")
    log = read_bag(args.file, args.topic, joints, args.stamps, args.torque_topic,
                   nonfinite="drop" if args.drop_nonfinite else "refuse")
    scale: dict[str, Any] = _pairs(args.scale, "--scale")
    if args.torque_scale is not None:
        if args.torque_topic is None:
            raise DataError("--torque-scale applies to --torque-topic; use --scale tau=... "
                            "for the messages' effort")
        scale["tau"] = args.torque_scale
    return preprocess(log, _preprocessing(args, len(joints), scale), metadata=meta)


def _preprocessing(args: argparse.Namespace, dof: int, scale: dict[str, Any]) -> Preprocessing:
    """The grid, filter, derivatives and units the import flags ask for."""
    scale = {k: parse_scale(v, dof) if k in ("q", "qd", "tau") else v
             for k, v in scale.items()}
    if args.no_filter and args.cutoff:
        raise DataError("--no-filter and --cutoff disagree: give one")
    cutoff: dict[str, Any] = {}  # the signals not named are not filtered
    for name, value in _pairs(args.cutoff, "--cutoff").items():
        cutoff[name] = None if value == "none" else "auto" if value == "auto" else _hz(value,
                                                                                       name)
    return Preprocessing(rate=args.rate, max_gap=args.max_gap, cutoff=cutoff,
                         derive=args.derive, derivative=args.derivative,
                         savgol_window=args.savgol_window, savgol_order=args.savgol_order,
                         scale=scale)


def _window(text: str) -> int | str:
    """``--savgol-window``: ``auto`` or an odd count of samples (>= 3)."""
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"give 'auto' or an odd number of samples, got "
                                         f"{text!r}") from None
    if value < 3 or value % 2 == 0:
        raise argparse.ArgumentTypeError(f"the window must be odd and >= 3, got {value}")
    return value


def _hz(text: str, name: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise DataError(f"--cutoff {name}={text!r}: give Hz, 'auto' or 'none'") from None


# -- printing ---------------------------------------------------------------------------
def _print_summary(summary: dict[str, Any], path: Path) -> None:
    print(f"{path}: {summary['samples']} samples, {summary['dof']} DoF, "
          f"{summary['trajectories']} trajectories, {summary['duration_s']:.3g} s")
    if "robot" in summary:
        print(f"  robot {summary['robot']}, rate {summary.get('rate_hz', '?')} Hz")
    th = summary["static_thresholds"]
    print(f"  static samples: {summary['static_samples']} (|qd| <= {th['speed_rad_s']} rad/s, "
          f"|qdd| <= {th['accel_rad_s2']} rad/s^2)")
    if "tracking_rms_rad" in summary:
        print(f"  controller tracking RMS error: {summary['tracking_rms_rad']:.3g} rad")
    for name, rms in summary["rms"].items():
        unit = summary["units"].get(name, "")
        print(f"  RMS {name:<6} ({unit:>7}): " + "  ".join(f"{v:9.4g}" for v in rms))
