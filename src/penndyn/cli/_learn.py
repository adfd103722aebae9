"""Sub-commands that train, evaluate, control with and reproduce: train, evaluate, control,
reproduce, and the main job ``run``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from penndyn import _folders, robots, train
from penndyn import data as data_mod
from penndyn._io import atomic_write_text
from penndyn.cli._args import count, output_file, positive, real_or_auto
from penndyn.data import Dataset
from penndyn.errors import PenndynError
from penndyn.metrics import nmse_per_joint
from penndyn.models import FRICTION_HEADS, MASS_MODELS
from penndyn.reproduce import REPRODUCTIONS

DEFAULT_HIDDEN = {"lnn": "64,64,64,64", "penn": "64,64,64,64", "tspenn": "64,64,64,64"}


#: What ``penndyn baseline --method`` fits.
BASELINE_METHODS = ("least-squares", "mlp", "knn", "gp")


#: --chain's help, for train and baseline.
CHAIN_HELP = ("with a URDF --robot: the arm to take out of a larger robot, BASE_LINK:TIP_LINK "
              "or the joint names in the data's order (comma-separated); the other joints "
              "are locked at their neutral position")


def add_parsers(sub) -> None:
    p = sub.add_parser("train", help="train an LNN, PENN or TS-PENN on a data set")
    p.add_argument("data", type=Path, help="data set (.npz)")
    p.add_argument("--model", required=True, choices=["lnn", "penn", "tspenn"])
    p.add_argument("--alpha", default="auto",
                   help="torque scaling: auto (per joint when the joints' RMS torques differ "
                   "25-fold or more, 10-fold for tspenn, else scalar), scalar (the paper's "
                   "one alpha, chosen from the data), per-joint (a scale per joint and input "
                   "normalization, chosen from the data) or a number (that scalar alpha)")
    p.add_argument("--hidden", help="hidden widths of the mass network, e.g. 64,64,64,64")
    p.add_argument("--gravity-hidden", help="tspenn: widths of the gravity network")
    p.add_argument("--friction-hidden", help="penn, tspenn: widths of the friction network")
    p.add_argument("--friction-head", choices=list(FRICTION_HEADS),
                   help="penn, tspenn: what models friction: the structured head (viscous, "
                   "Coulomb, Stribeck per joint, which keeps dry friction's step at rest; "
                   "the default), the paper's network f(qd) (the default when "
                   "--friction-hidden is given) or both")
    p.add_argument("--mass-model", default="auto", choices=["auto", *MASS_MODELS],
                   help="what models H(q), c and g: chain (link inertias and rotor inertias "
                   "learned on the kinematic chain of --robot: exact rigid-body structure, "
                   "for arms whose kinematics are known), network (the paper's networks, "
                   "no kinematics needed) or auto (chain when --robot is given)")
    p.add_argument("--robot", help="the arm's kinematics (preset, real arm or URDF) for the "
                   "chain mass model; its inertial parameters are not used")
    p.add_argument("--chain", metavar="BASE:TIP|J1,J2,...", help=CHAIN_HELP)
    p.add_argument("--activation", default="tanh", choices=["tanh", "softplus"])
    p.add_argument("--steps", type=count(1), help="the budget in optimizer steps (default "
                   f"{train.DEFAULT_STEPS} unless --epochs is given): it does not shrink with "
                   "the data; --static-epochs, --refine-epochs and --patience keep their "
                   "proportion to --epochs")
    p.add_argument("--epochs", type=count(1), help="the budget in epochs instead of --steps")
    p.add_argument("--validation", choices=list(train.VALIDATION_SPLITS),
                   default="trajectories", help="how validation and test samples are cut: "
                   "whole trajectories (unseen motion), segments of equal duration (unseen "
                   "stretches) or random rows (interpolation between training states)")
    p.add_argument("--joint-weighting", choices=list(train.JOINT_WEIGHTINGS),
                   default=train.TrainConfig.joint_weighting,
                   help="with a per-joint torque scale: variance weighs each joint's squared "
                   "error by its torque's mean square over its variance (the loss is the "
                   "joints' mean nMSE: a joint whose torque is mostly a constant counts by "
                   "its variation); none: one unweighted MSE; auto (the default): variance "
                   "for the network mass model, none for the chain")
    p.add_argument("--static-epochs", type=count(0), default=train.TrainConfig.static_epochs)
    p.add_argument("--refine-epochs", type=count(0), default=train.TrainConfig.refine_epochs,
                   help="tspenn: epochs of joint refinement after the two steps (0: the "
                   "paper's two steps only)")
    p.add_argument("--batch-size", type=count(1), default=train.TrainConfig.batch_size)
    p.add_argument("--lr", type=positive(), default=train.TrainConfig.learning_rate)
    p.add_argument("--patience", type=count(1), default=train.TrainConfig.patience)
    p.add_argument("--speed-tol", type=real_or_auto(0), default="auto",
                   help="tspenn: static samples have |qd| <= this (rad/s); auto: "
                   f"{data_mod.STATIC_NOISE_FACTOR:g} x the log's noise std of qd, at least "
                   f"{train.TrainConfig.speed_tol:g}")
    p.add_argument("--accel-tol", type=real_or_auto(0), default="auto",
                   help="tspenn: static samples have |qdd| <= this (rad/s^2); auto: "
                   f"{data_mod.STATIC_NOISE_FACTOR:g} x the log's noise std of qdd, at least "
                   f"{train.TrainConfig.accel_tol:g}")
    p.add_argument("--seed", type=count(0), default=0)
    p.add_argument("--threads", type=count(1, 1024), default=2)
    p.add_argument("--compile", action="store_true", help="torch.compile the torque (faster "
                   "steps after a compile of tens of seconds)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.add_argument("--force", action="store_true", help="replace a finished model in --out "
                   "(after the new one is trained; a folder penndyn did not write is never "
                   "changed)")
    p.add_argument("--out", type=Path, required=True, help="model folder")
    p.add_argument("--json", type=output_file, metavar="FILE", help="also write the metrics here")
    p.set_defaults(handler=cmd_train)

    p = sub.add_parser("baseline", help="what a user would pick instead, on the same data and "
                       "split as train: least-squares identification (the robot's URDF), a "
                       "black-box MLP, k nearest neighbours or a sparse Gaussian process")
    p.add_argument("data", type=Path, help="data set (.npz)")
    p.add_argument("--method", required=True, choices=list(BASELINE_METHODS))
    p.add_argument("--test", type=Path, metavar="TEST.npz", help="score on this data set "
                   "(all of DATA then fits: training and validation parts only)")
    p.add_argument("--validation", choices=list(train.VALIDATION_SPLITS),
                   default="trajectories", help="how the validation (and test) parts are cut, "
                   "as penndyn train's --validation")
    p.add_argument("--robot", help="least-squares: the robot (preset, real arm or URDF) whose "
                   "kinematics the regressor uses; default: the data set's robot")
    p.add_argument("--chain", metavar="BASE:TIP|J1,J2,...", help=CHAIN_HELP)
    p.add_argument("--coulomb-velocity", type=positive(), default=0.01,
                   help="least-squares: the Coulomb column is tanh(qd / this) (rad/s)")
    p.add_argument("--hidden", help="mlp: hidden widths (default: as many parameters as "
                   "penndyn train's PENN)")
    p.add_argument("--steps", type=count(1), help="mlp: the budget in optimizer steps "
                   f"(default {train.DEFAULT_STEPS} unless --epochs is given)")
    p.add_argument("--epochs", type=count(1), help="mlp: the budget in epochs instead")
    _gp_options(p)
    p.add_argument("--save", type=Path, metavar="DIR", help="write the fitted model to DIR "
                   "(penndyn evaluate DIR DATA scores it)")
    p.add_argument("--force", action="store_true", help="replace a baseline --save holds")
    p.add_argument("--seed", type=count(0), default=0)
    p.add_argument("--threads", type=count(1, 1024), default=2)
    p.add_argument("--json", type=output_file, metavar="FILE")
    p.set_defaults(handler=cmd_baseline)

    p = sub.add_parser("hybrid", help="a trained PENN corrected by k nearest neighbours, an "
                       "MLP or a sparse GP of what it misses, or stacked with black-box "
                       "models of the torque (the hybrids reproduce real compares), fitted "
                       "on the model's own training and validation parts")
    p.add_argument("model", type=Path, help="model folder (penndyn train --out)")
    p.add_argument("data", type=Path, help="the data set the model was trained on (.npz): "
                   "the model's split of it is used again")
    p.add_argument("--residual", required=True, choices=train.HYBRID_KINDS,
                   help="knn: k-NN on the residual, the physics' correction of the neighbours "
                   "blended per joint; mlp, gp: an MLP or sparse GP fitted to the residual; "
                   "gp-blend: the GP of the torque corrected by the model; mlp+X: X on the "
                   "model plus its MLP residual; per-joint: per joint the one of the model "
                   "and these of the lowest validation nMSE; stack: per joint the convex "
                   "combination of the best of those and black-box models of the torque "
                   "(MLP, GP; k-NN too where the model was validated by rows) that fits "
                   "the validation part best")
    p.add_argument("--test", type=Path, metavar="TEST.npz", help="score on this data set "
                   "(default: the model's test part of DATA, which then the correction "
                   "does not see; with --test it joins the correction's training part)")
    p.add_argument("--hidden", help="the residual MLP's hidden widths (default: as many "
                   "parameters as the PENN)")
    p.add_argument("--steps", type=count(1), default=train.DEFAULT_STEPS,
                   help="the residual MLP's budget in optimizer steps")
    _gp_options(p)
    p.add_argument("--save", type=Path, metavar="DIR", help="write the hybrid to DIR (its "
                   "PENN copied in; penndyn evaluate DIR DATA scores it)")
    p.add_argument("--force", action="store_true", help="replace a hybrid --save holds")
    p.add_argument("--threads", type=count(1, 1024), default=2)
    p.add_argument("--json", type=output_file, metavar="FILE")
    p.set_defaults(handler=cmd_hybrid)

    p = sub.add_parser("evaluate", help="torque error and latent errors of a model on data")
    p.add_argument("model", type=Path, help="model folder")
    p.add_argument("data", type=Path, help="data set (.npz)")
    p.add_argument("--json", type=output_file, metavar="FILE")
    p.set_defaults(handler=cmd_evaluate)

    p = sub.add_parser("control", help="closed-loop tracking with learned models")
    p.add_argument("models", type=Path, nargs="+", help="model folders")
    p.add_argument("--robot", required=True)
    p.add_argument("--seconds", type=positive(1e6), default=50.0)
    p.add_argument("--seed", type=count(0), default=12345, help="seed of the unseen reference")
    p.add_argument("--on", metavar="TARGET", help="processor in the loop: the torque "
                   "computed by the firmware on this simulated board each period (arduino-mega, "
                   "mkr1000, stm32f4, rpi-zero)")
    p.add_argument("--int8", action="store_true", help="--on: the int8 firmware (needs --data)")
    p.add_argument("--data", type=Path, help="--on --int8: calibration data set (.npz)")
    p.add_argument("--rate", type=positive(1e5), default=200.0,
                   help="--on: control rate (Hz); the period is the deadline")
    p.add_argument("--backend", choices=("auto", "numpy", "c"), default="auto",
                   help="the models' torque in the loop: auto (the network mass model as a "
                   "float64 numpy snapshot, the chain as its generated C built for this "
                   "machine where gcc is found), numpy (a float64 snapshot in Python: torch "
                   "for the chain), or c (the generated C for every model; needs gcc)")
    p.add_argument("--json", type=output_file, metavar="FILE")
    p.set_defaults(handler=cmd_control)

    p = sub.add_parser("reproduce", help="reproduce a figure or table of the paper")
    p.add_argument("what", choices=list(REPRODUCTIONS))
    p.add_argument("--quick", action="store_true", help="tiny budget, for tests")
    p.add_argument("--robots", help="table1: comma-separated subset of robot-a..robot-g; "
                   "arms: a subset of robot-light, robot-coulomb, robot-7dof, panda, ur5")
    p.add_argument("--methods", help="arms: a subset of tspenn, penn, mlp, least-squares")
    p.add_argument("--report-only", action="store_true", help="arms, noise: fit nothing, "
                   "report every fit journaled in --out (runs of subsets add up)")
    p.add_argument("--splits", help="arms: extrapolation splits, a subset of speed, "
                   "workspace ('none': held-out motion only); real: a subset of given, "
                   "segments")
    p.add_argument("--data", type=Path, metavar="DIR", help="real: a data set folder "
                   "(train.csv, test.csv, dataset.json, optional robot.urdf) or a folder of "
                   "them (default: the shipped data/real)")
    p.add_argument("--friction-head", choices=list(FRICTION_HEADS),
                   help="arms: the PENNs' friction model (default: penndyn train's)")
    p.add_argument("--mass-model", choices=list(MASS_MODELS),
                   help="arms: the PENNs' mass model (default: chain, what penndyn train "
                   "does given the arm's URDF; network: the paper's networks)")
    p.add_argument("--seed", type=count(0), default=0)
    p.add_argument("--threads", type=count(1, 1024), default=2, help="torch threads for training")
    p.add_argument("--workers", type=count(1, 1024), default=2, help="fig8/fig9: parallel children")
    p.add_argument("--target", help="fig8/fig9: the board whose "
                   "latency the 5 ms deadline is on (default stm32f4)")
    p.add_argument("--int8", action="store_true", help="fig8/fig9: the int8 build's latency "
                   "(default: float32)")
    p.add_argument("--out", type=Path, help="output folder (default reproductions/WHAT)")
    p.add_argument("--json", type=output_file, metavar="FILE")
    p.set_defaults(handler=cmd_reproduce)


def _gp_options(p: argparse.ArgumentParser) -> None:
    """The sparse GP's settings, for baseline and hybrid."""
    p.add_argument("--inducing", type=count(1), default=256, help="gp: inducing points")
    p.add_argument("--gp-iterations", type=count(1), default=100,
                   help="gp: Adam steps on the marginal likelihood per joint")


def _widths(text: str | None) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        widths = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise PenndynError(f"widths must be integers separated by commas, got {text!r}") from None
    return widths


def _per_joint(errors: list[float]) -> str:
    """Per-joint errors (%) on one line, the worst one named."""
    worst = max(range(len(errors)), key=errors.__getitem__)
    return (" ".join(f"{e:.3g}" for e in errors)
            + f"; worst joint {worst} at {errors[worst]:.3g} %")


def _nmse(values: list[float]) -> str:
    """nMSE per joint on one line with their mean."""
    return " ".join(f"{v:.3g}" for v in values) + f" (mean {sum(values) / len(values):.3g})"


def write_json(path: Path | None, payload: Any) -> None:
    """Write ``payload`` to ``path`` as JSON (atomically) when a path is given."""
    if path is not None:
        atomic_write_text(path, json.dumps(payload, indent=2) + "\n")


def progress() -> bool:
    """Progress bars only on a terminal."""
    return sys.stderr.isatty()


def cmd_baseline(args: argparse.Namespace) -> int:
    from penndyn.data import join  # noqa: PLC0415
    from penndyn.models import ModelConfig  # noqa: PLC0415

    options = {"--hidden": ("mlp",), "--steps": ("mlp",), "--epochs": ("mlp",),
               "--inducing": ("gp",), "--gp-iterations": ("gp",),
               "--robot": ("least-squares",), "--chain": ("least-squares",)}
    for flag, methods in options.items():
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        default = {"--inducing": 256, "--gp-iterations": 100}.get(flag)
        if value is not None and value != default and args.method not in methods:
            raise PenndynError(f"{flag} applies to --method {' or '.join(methods)}, not "
                               f"{args.method}")
    if args.steps is not None and args.epochs is not None:
        raise PenndynError("give the budget as --steps or as --epochs, not both")
    if args.save is not None:
        _folders.ownership(args.save, "baseline")  # refused before any work
    data = Dataset.load(args.data)
    test_data = Dataset.load(args.test) if args.test else None
    if test_data is not None and test_data.dof != data.dof:
        raise PenndynError(f"--test {args.test} has {test_data.dof} joints, {args.data} "
                           f"{data.dof}")
    tc = train.TrainConfig(seed=args.seed, threads=args.threads, validation=args.validation,
                           split=(0.8, 0.15, 0.05) if test_data is not None else (0.7, 0.15,
                                                                                   0.15))
    train_set, val_set, test_set = train.split_for_training(data, tc)
    if test_data is not None:  # all of DATA fits; the sliver split off joins training
        train_set, test_set = join([train_set, test_set]), test_data
    info: dict[str, Any] = {"method": args.method, "train_samples": len(train_set),
                            "validation_samples": len(val_set),
                            "test_samples": len(test_set), "validation_split": args.validation,
                            "test": str(args.test) if args.test else "split off DATA"}
    robot_name = None
    if args.method == "least-squares":
        robot_name = args.robot or data.metadata.get("robot")
        if not robot_name:
            raise PenndynError("least squares needs the robot's kinematics: --robot NAME|URDF")
        model = train.fit_least_squares(robots.load(robot_name, chain=args.chain), train_set,
                                        args.coulomb_velocity, seed=args.seed)
        info["base_parameters"] = model.parameters
    elif args.method == "mlp":
        widths = _widths(args.hidden)
        if widths is None:
            widths = train.mlp_hidden_like(ModelConfig("penn", data.dof,
                                                       _widths(DEFAULT_HIDDEN["penn"])))
        if any(w < 1 for w in widths) or not widths:
            raise PenndynError(f"--hidden widths must be >= 1, got {args.hidden!r}")
        steps = (train.DEFAULT_STEPS if args.epochs is None and args.steps is None
                 else args.steps)
        model = train.train_mlp(train_set, val_set, widths,
                                epochs=args.epochs or train.TrainConfig.epochs, steps=steps,
                                seed=args.seed, threads=args.threads)
        info.update(hidden=list(widths), parameters=train.parameter_count(model))
    elif args.method == "knn":
        model = train.fit_knn(train_set, val_set)
        info.update(k=model.k, weights=model.weights)
    else:
        model = train.fit_sparse_gp(train_set, val_set, inducing=args.inducing,
                                    iterations=args.gp_iterations, seed=args.seed,
                                    threads=args.threads)
        info.update(inducing=model.inducing, iterations_kept=model.iterations)
    info["fit_seconds"] = model.fit_seconds
    scores = train.baseline_errors(model, test_set)
    pred = scores.pop("predictions")
    info.update(scores)
    info["nmse_per_joint"] = nmse_per_joint(pred["total"], test_set.tau_m).tolist()
    info["nmse"] = float(np.mean(info["nmse_per_joint"]))
    chosen = {"knn": lambda: f" (k = {model.k}, {model.weights} weights, chosen on "
                             "validation)"}.get(args.method, lambda: "")()
    print(f"{args.method} on {args.data} (fitted on {len(train_set)} samples in "
          f"{info['fit_seconds']:.1f} s){chosen}: test torque error "
          f"{info['torque_error_percent']:.3f} %")
    print("  per joint (%): " + _per_joint(info["torque_error_percent_per_joint"]))
    print("  nMSE per joint: " + _nmse(info["nmse_per_joint"]))
    if args.method == "least-squares":
        friction = {k: v for k, v in model.parameters.items()
                    if k.endswith((".viscous", ".coulomb"))}
        print("  friction: " + ", ".join(f"{k} {v:.4g}" for k, v in friction.items()))
    if args.save is not None:
        train.save_baseline(model, args.save, robot_name, force=args.force,
                            extra={"trained_on": str(args.data)})
        print(f"  saved to {args.save}")
    write_json(args.json, info)
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    if args.steps is not None and args.epochs is not None:
        raise PenndynError("give the budget as --steps or as --epochs, not both")
    data = Dataset.load(args.data)
    alpha = train.alpha_option(args.alpha)
    config = train.model_config_for(
        args.model, data.dof, robot=args.robot, chain=args.chain, mass_model=args.mass_model,
        hidden=_widths(args.hidden or DEFAULT_HIDDEN[args.model]),
        gravity_hidden=_widths(args.gravity_hidden),
        friction_hidden=_widths(args.friction_hidden), activation=args.activation,
        friction_head=args.friction_head)
    mass_model = config.mass_model
    steps = (train.DEFAULT_STEPS if args.epochs is None and args.steps is None
             else args.steps)
    speed_tol, accel_tol = args.speed_tol, args.accel_tol
    if "auto" in (speed_tol, accel_tol):
        chosen = data_mod.static_tolerances(data)
        if args.model == "tspenn":
            print(f"penndyn train: {data_mod.describe_tolerances(chosen)}"
                  + ("" if speed_tol == accel_tol == "auto" else " (where auto)"), flush=True)
        speed_tol = chosen["speed_tol"] if speed_tol == "auto" else speed_tol
        accel_tol = chosen["accel_tol"] if accel_tol == "auto" else accel_tol
    tc = train.TrainConfig(
        epochs=args.epochs or train.TrainConfig.epochs, steps=steps,
        validation=args.validation, static_epochs=args.static_epochs,
        refine_epochs=args.refine_epochs, batch_size=args.batch_size,
        learning_rate=args.lr, patience=args.patience, speed_tol=speed_tol,
        accel_tol=accel_tol, seed=args.seed, threads=args.threads, compile=args.compile,
        joint_weighting=args.joint_weighting,
    )
    result = train.train(data, config, tc, out=args.out, alpha=alpha, resume=args.resume,
                         progress=progress(), force=args.force)
    m = result.metrics
    print(f"{args.out}: {m['kind']}, mass model {mass_model}, alpha {m['alpha']:g} "
          f"({m['alpha_source']}), "
          f"validation error {m['validation_error_percent']:.3f} %, test error "
          f"{m['test_error_percent']:.3f} %, {m['train_seconds']:.1f} s")
    print("  test error per joint (%): " + _per_joint(m["test_error_percent_per_joint"]))
    print("  test nMSE per joint: " + _nmse(m["test_nmse_per_joint"]))
    budget = (f"{m['optimizer_steps']} optimizer steps"
              + ("" if tc.steps is None else f" (budget {tc.steps})"))
    state = {True: "converged", False: "NOT converged (the training loss still fell by "
             f"{100 * m.get('last_tenth_train_loss_gain', 0):.1f} % over the last tenth: raise "
             "--steps)", None: "convergence not judged"}[m.get("converged")]
    print(f"  {budget}, validation by {m['validation_split']}: {state}; on its own training "
          f"rows {m['train_error_percent']:.3f} %, nMSE {_nmse(m['train_nmse_per_joint'])}")
    if m.get("joint_weights"):
        print("  loss weight per joint (mean square over variance of each joint's "
              "torque): " + " ".join(f"{w:.3g}"
                                                               for w in m["joint_weights"]))
    if m.get("friction_law"):
        law = robots.JointFriction.make(data.dof, **m["friction_law"])
        print(f"  identified friction: {law.describe()}")
    if result.model.chain is not None:
        mass, _, _ = result.model.chain.inertias()
        armature = result.model.chain.armature()
        print("  identified links (only the combinations that move the torque are "
              "determined): mass (kg) " + " ".join(f"{v:.4g}" for v in mass.tolist())
              + "; armature (kg m^2) " + " ".join(f"{v:.3g}" for v in armature.tolist()))
    write_json(args.json, m)
    return 0


def cmd_hybrid(args: argparse.Namespace) -> int:
    from penndyn.models import ModelConfigError  # noqa: PLC0415
    from penndyn.train._folder import CONFIG, read_json  # noqa: PLC0415

    if args.save is not None:  # refused before any work
        if _folders.ownership(args.save, "hybrid") == "ours" and not args.force and \
                train.is_hybrid(args.save):
            raise PenndynError(f"{args.save} already holds a hybrid; use --force or another "
                               "--save")
    if train.is_baseline(args.model) or train.is_hybrid(args.model):
        raise PenndynError(f"{args.model} is not a model folder of penndyn train (a hybrid "
                           "corrects a trained PENN)")
    model = train.load_model(args.model)
    try:
        saved = read_json(Path(args.model) / CONFIG, "model folder")
        tc = train.TrainConfig.from_dict(saved["train"])
        samples = int(saved["data"]["samples"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelConfigError(f"{args.model}/{CONFIG} does not record how the model was "
                               f"trained ({type(exc).__name__}: {exc})") from None
    data = Dataset.load(args.data)
    if data.dof != model.config.dof or len(data) != samples:
        raise PenndynError(f"{args.model} was trained on {samples} samples of "
                           f"{model.config.dof} joints, {args.data} has {len(data)} of "
                           f"{data.dof}: give the data set it was trained on")
    train_set, val_set, test_set = train.split_for_training(data, tc)
    if args.test is not None:  # as baseline --test: the model's test part joins training
        from penndyn.data import join  # noqa: PLC0415

        given = Dataset.load(args.test)
        if given.dof != data.dof:
            raise PenndynError(f"--test {args.test} has {given.dof} joints, {args.data} "
                               f"{data.dof}")
        train_set, test_set = (join([train_set, test_set]) if len(test_set) else train_set,
                               given)
    if len(test_set) == 0:
        raise PenndynError(f"the model's split leaves no test part of {args.data}: give "
                           "--test TEST.npz")
    hidden = _widths(args.hidden) or train.mlp_hidden_like(model.config)
    if any(w < 1 for w in hidden):
        raise PenndynError(f"--hidden widths must be >= 1, got {args.hidden!r}")
    budget = train.HybridBudget(tuple(hidden), steps=args.steps, gp_inducing=args.inducing,
                                gp_iterations=args.gp_iterations, seed=tc.seed,
                                threads=args.threads)
    hybrid = train.fit_hybrid(model, train_set, val_set, args.residual, budget,
                              validation=tc.validation)
    info: dict[str, Any] = {"residual": args.residual, "model": str(args.model),
                            "train_samples": len(train_set),
                            "validation_samples": len(val_set), "test_samples": len(test_set),
                            "test": str(args.test) if args.test else "the model's test part",
                            "validation_nmse": hybrid.validation_nmse}
    for key, scored in (("model_alone", model), ("hybrid", hybrid)):
        scores = train.baseline_errors(scored, test_set)
        pred = scores.pop("predictions")
        per_joint = nmse_per_joint(pred["total"], test_set.tau_m).tolist()
        info[key] = {**scores, "nmse_per_joint": per_joint, "nmse": float(np.mean(per_joint))}
    own = train.base_latents(model, val_set.q, val_set.qd, val_set.qdd)["total"]
    info["model_validation_nmse"] = float(np.mean(nmse_per_joint(own, val_set.tau_m)))
    h, alone = info["hybrid"], info["model_alone"]
    print(f"{args.model} + {args.residual} on {args.test or args.data} "
          f"({len(test_set)} test samples): test torque error "
          f"{h['torque_error_percent']:.3f} % (the model alone "
          f"{alone['torque_error_percent']:.3f} %), nMSE {h['nmse']:.4g} "
          f"({alone['nmse']:.4g})")
    print("  per joint (%): " + _per_joint(h["torque_error_percent_per_joint"]))
    print("  nMSE per joint: " + _nmse(h["nmse_per_joint"]))
    if args.residual == train.PER_JOINT:
        print("  per joint: " + " ".join(hybrid.names))
        info["per_joint"] = hybrid.names
    if args.residual == train.STACK:
        info["stack_weights"] = {name: [row[i] for row in hybrid.weights]
                                 for i, name in enumerate(hybrid.names)
                                 if hybrid.models[i] is not None}
        share = [sum(w for n, w in zip(hybrid.names, row, strict=True)
                     if n not in train.BLACK_BOXES) for row in hybrid.weights]
        info["physics_share_per_joint"] = share
        boxes = train.stacked_black_boxes(tc.validation)
        info["stacked_black_boxes"] = list(boxes)
        print("  weight of the model and its hybrids per joint (the rest: black boxes of "
              "the torque): " + " ".join(f"{v:.2f}" for v in share))
        left_out = [b for b in train.BLACK_BOXES if b not in boxes]
        print(f"    black boxes stacked: {', '.join(boxes)} (validation by "
              f"{tc.validation}" + (f": not {', '.join(left_out)}, which cannot "
                                    "extrapolate)" if left_out else ")"))
        for name, ws in info["stack_weights"].items():
            print(f"    {name}: " + " ".join(f"{v:.2f}" for v in ws))
    print(f"  validation nMSE {hybrid.validation_nmse:.4g} (the model alone "
          f"{info['model_validation_nmse']:.4g}), chosen on {len(val_set)} validation "
          "samples")
    if args.save is not None:
        train.save_hybrid(hybrid, args.save, args.model, force=args.force,
                          extra={"trained_on": str(args.data)})
        print(f"  saved to {args.save}")
    write_json(args.json, info)
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from penndyn.eval import evaluate  # noqa: PLC0415

    data = Dataset.load(args.data)
    if train.is_baseline(args.model):
        return _evaluate_baseline(args, train.load_baseline(args.model), data)
    if train.is_hybrid(args.model):
        return _evaluate_baseline(args, train.load_hybrid(args.model), data, "a hybrid")
    model = train.load_model(args.model)
    result = evaluate(model, data)
    print(f"{args.model} on {args.data} ({result['samples']} samples): torque error "
          f"{result['torque_error_percent']:.3f} %")
    print("  per joint (%): " + _per_joint(result["torque_error_percent_per_joint"]))
    print("  nMSE per joint: " + _nmse(result["nmse_per_joint"]))
    print("  MAE (N m): " + "  ".join(f"{k} {v:.4g}" for k, v in result["mae"].items()))
    write_json(args.json, result)
    return 0


def _evaluate_baseline(args: argparse.Namespace, model: Any, data: Dataset,
                       what: str = "a baseline") -> int:
    """``evaluate`` of a baseline or hybrid folder: the torque only (a black box has no
    latents; least squares' and a hybrid's PENN's are not scored here)."""
    if model.latents(data.q[:1], data.qd[:1], data.qdd[:1])["total"].shape[1] != data.dof:
        raise PenndynError(f"{args.model} was fitted for another number of joints than "
                           f"{args.data}'s {data.dof}")
    scores = train.baseline_errors(model, data)
    pred = scores.pop("predictions")
    per_joint = nmse_per_joint(pred["total"], data.tau_m).tolist()
    result = {"samples": len(data), **scores, "nmse_per_joint": per_joint,
              "nmse": float(np.mean(per_joint))}
    print(f"{args.model} ({what}) on {args.data} ({len(data)} samples): torque error "
          f"{result['torque_error_percent']:.3f} %")
    print("  per joint (%): " + _per_joint(result["torque_error_percent_per_joint"]))
    print("  nMSE per joint: " + _nmse(per_joint))
    write_json(args.json, result)
    return 0


def cmd_control(args: argparse.Namespace) -> int:
    from penndyn.control import compare_tracking, model_dynamics  # noqa: PLC0415

    robot = robots.load(args.robot)
    if args.on:
        return _control_in_the_loop(args, robot)
    if args.int8 or args.data:
        raise PenndynError("--int8 and --data go with --on TARGET (processor in the loop)")
    models = {}
    for folder in args.models:
        model = train.load_model(folder)
        if model.config.dof != robot.dof:
            raise PenndynError(f"model {folder} has {model.config.dof} joints, robot "
                               f"{robot.name} has {robot.dof}")
        models[f"{model.config.kind} ({folder.name})"] = model
    from penndyn.embedded import controller_dynamics, host_dynamics  # noqa: PLC0415

    backends: dict[str, str] = {}

    def dynamics(model):
        name = next(k for k, m in models.items() if m is model)
        if args.backend == "c":
            backends[name] = "c"
            return host_dynamics(model)
        if args.backend == "numpy":
            backends[name] = "numpy" if model.config.mass_model == "network" else "torch"
            return model_dynamics(model)
        found, backends[name] = controller_dynamics(model)
        return found

    result = compare_tracking(robot, models, seconds=args.seconds, seed=args.seed,
                              dynamics=dynamics)
    result["backend"] = args.backend
    result["backends"] = backends
    _print_tracking(result)
    write_json(args.json, result)
    return 0


def _control_in_the_loop(args: argparse.Namespace, robot) -> int:
    from penndyn.embedded import PIL_TARGETS, pil_control  # noqa: PLC0415

    if args.on not in PIL_TARGETS:
        raise PenndynError(f"--on: processor-in-the-loop runs on {', '.join(PIL_TARGETS)}, "
                           f"not {args.on!r}")
    if len(args.models) != 1:
        raise PenndynError("--on takes one model folder")
    model = train.load_model(args.models[0])
    calibration = None
    if args.int8:
        if args.data is None:
            raise PenndynError("--int8 needs --data DATA.npz to calibrate the activations")
        data = Dataset.load(args.data)
        if data.dof != model.config.dof:
            raise PenndynError(f"--data has {data.dof} joints, the model {model.config.dof}")
        calibration = (data.q, data.qd)
    if args.backend != "auto":
        raise PenndynError("--backend is for the loop in Python; --on runs the firmware")
    result = pil_control(model, robot, args.on, args.int8, calibration, rate=args.rate,
                         seconds=args.seconds, seed=args.seed, progress=progress())
    print_pil(result.report)
    write_json(args.json, result.report)
    return 0


def print_pil(r: dict[str, Any]) -> None:
    """The figures of a processor-in-the-loop run, as ``penndyn control --on`` prints them."""
    kind = "int8" if r["int8"] else "float32"
    print(f"processor in the loop: {kind} firmware on the simulated {r['board']}, "
          f"{r['rate_hz']:g} Hz ({r['period_ms']:.3g} ms deadline), {r['steps']} steps")
    print(f"  channel: {r['channel']}")
    for name, rms in r["tracking_rms_rad"].items():
        print(f"  tracking RMS, {name:<20} {rms:.4g} rad")
    print(f"  firmware / python float model: {r['tracking_ratio_firmware_over_python']:.2f}x")
    ins, cyc = r["instructions"], r["cycles"]
    if cyc["exact"]:
        print(f"  cycles per step: {cyc['min']:.0f} .. {cyc['max']:.0f} (exact, simavr)")
    else:
        print(f"  instructions per step: {ins['min']:.0f} .. {ins['max']:.0f} (counted in "
              f"QEMU); cycles (estimated, {cyc['cycles_per_instruction']:.2f} per "
              f"instruction) up to {cyc['max']:.0f}")
    w = r["worst_step"]
    print(f"  worst step {w['latency_ms']:.3f} ms at t = {w['t_s']:.3f} s against the "
          f"{w['period_ms']:.3g} ms period; missed deadlines: {r['missed_deadlines']}")


def _print_tracking(result: dict[str, Any]) -> None:
    print(f"tracking {result['robot']} for {result['seconds']:g} s on an unseen reference:")
    print(f"  {'controller':<28} {'RMS error (rad)':>16} {'step (us)':>10}  torque through")
    backends = result.get("backends", {})
    for name, row in result["results"].items():
        print(f"  {name:<28} {row['tracking_rms_rad']:>16.4g} {row['step_us']:>10.1f}  "
              f"{backends.get(name, '')}".rstrip())


#: The options of ``reproduce`` that take comma-separated lists ('none': an empty one).
LIST_OPTIONS = ("robots", "methods", "splits")


def cmd_reproduce(args: argparse.Namespace) -> int:
    what = REPRODUCTIONS[args.what]
    options = {}
    for name in ("robots", "methods", "splits", "data", "friction_head", "mass_model",
                 "report_only", "threads", "workers", "target", "int8"):
        value = getattr(args, name)
        if name in what.options:
            if value not in (None, False):
                options[name] = (() if value == "none" else tuple(value.split(","))
                                 ) if name in LIST_OPTIONS else value
        elif value not in (None, False) and name not in ("threads", "workers"):
            takes = [k for k, r in REPRODUCTIONS.items() if name in r.options]
            raise PenndynError(f"--{name.replace('_', '-')} applies to reproduce "
                               f"{' and '.join(takes)}, not {args.what}")
    board = ("-" + args.target if args.target else "") + ("-int8" if args.int8 else "")
    out = args.out or Path("reproductions") / (what.stem + board
                                               + ("-quick" if args.quick else ""))
    if out.exists() and not out.is_dir():
        raise PenndynError(f"--out {out} exists and is not a folder")
    payload = what(out, args.quick, seed=args.seed, progress=progress(), **options)
    print((out / f"{what.stem}.md").read_text())
    print(f"written to {out}")
    write_json(args.json, payload)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """Simulate the default robot, train TS-PENN, evaluate, control, write a report."""
    from penndyn import pipeline  # noqa: PLC0415

    settings = pipeline.RunSettings(args.robot, args.seconds, args.trajectories, args.rate,
                                    args.epochs, args.eval_seconds, args.seed)
    report = pipeline.run(args.out, settings, force=args.force, progress=progress(),
                          say=lambda text: print(f"penndyn run: {text}", flush=True))
    scores = report["evaluation"]
    print(f"torque error on unseen motion {scores['torque_error_percent']:.3f} %; MAE (N m): "
          + "  ".join(f"{k} {v:.4g}" for k, v in scores["mae"].items()))
    print("  per joint (%): " + _per_joint(scores["torque_error_percent_per_joint"]))
    _print_tracking(report["tracking"])
    print(f"penndyn run: report: {args.out / 'report.md'}", flush=True)
    write_json(args.json, report)
    return 0
