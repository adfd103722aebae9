"""The main job as a library function: simulate an arm, train TS-PENN, evaluate it on
unseen motion, close the control loop with it, and write a report folder.

>>> from penndyn import pipeline
>>> report = pipeline.run("penndyn-run", pipeline.RunSettings(epochs=5))  # doctest: +SKIP

``penndyn run`` parses its flags into ``RunSettings``, calls ``run`` and prints.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from penndyn import _folders, robots, sim, train
from penndyn._checks import number
from penndyn._io import atomic_write_text
from penndyn.control import compare_tracking
from penndyn.data import Dataset, plot_dataset
from penndyn.embedded import controller_dynamics
from penndyn.eval import evaluate, plot_latents
from penndyn.models import ModelConfig

#: Seeds of the run's other motions, offset from ``RunSettings.seed``: the unseen
#: evaluation motion and the closed-loop reference.
EVAL_SEED_OFFSET = 999
TRACKING_SEED_OFFSET = 4242


@dataclass(frozen=True)
class RunSettings:
    """What the main job does. Times in s, rates in Hz; ``epochs`` per TS-PENN step;
    ``learning_rate`` (Adam, the networks' steps 1 and 2) and ``refine_learning_rate``
    (step 3): 75 epochs from 0.01 reach a lower error than 150 from 0.003 in half the
    steps (docs/models.md)."""

    robot: str = robots.DEFAULT_ROBOT
    seconds: float = 20.0
    trajectories: int = 40
    rate: float = 50.0
    epochs: int = 75
    eval_seconds: float = 20.0
    seed: int = 0
    learning_rate: float = 1e-2
    refine_learning_rate: float = 1e-3

    def __post_init__(self) -> None:
        number("seconds", self.seconds, low=0, low_open=True)
        number("trajectories", self.trajectories, low=1, integer=True)
        number("rate", self.rate, low=0, low_open=True)
        number("epochs", self.epochs, low=1, integer=True)
        number("eval_seconds", self.eval_seconds, low=0, low_open=True)
        number("seed", self.seed, low=0, integer=True)
        number("learning_rate", self.learning_rate, low=0, low_open=True)
        number("refine_learning_rate", self.refine_learning_rate, low=0, low_open=True)


def run(out: str | Path, settings: RunSettings = RunSettings(), force: bool = False,
        say: Callable[[str], None] = lambda text: None, progress: bool = False
        ) -> dict[str, Any]:
    """Run the main job into the folder ``out`` and return its report (the figures of
    summary.json). The work is built beside ``out`` and swapped in when it succeeded; an
    earlier run there is replaced only with ``force``; a folder penndyn did not write is
    refused. ``say`` gets one line per stage."""
    with _folders.writing(Path(out), "run", force=force, exists=(
            f"{out} holds an earlier penndyn run; use --force to replace it (after the new "
            "one is done) or another --out")) as written:
        report = _run_into(settings, written.path, say, progress)
        written.settings = asdict(settings)
    return report


def _run_into(s: RunSettings, work: Path, say: Callable[[str], None], progress: bool
              ) -> dict[str, Any]:
    """The main job's work, written into ``work`` (swapped in by the caller)."""
    robot = robots.load(s.robot)
    say(f"simulating {s.trajectories} x {s.seconds:g} s of {robot.name} at "
        f"{s.rate:g} Hz")
    # Random-walk via points with short holds: many static poses for TS-PENN's step 1.
    refs = sim.random_trajectories(robot, s.trajectories, s.seconds, "mixed", s.seed,
                                   **sim.MANY_STATIC_POSES)
    data = sim.simulate(robot, refs, s.seconds, s.rate, seed=s.seed,
                        progress=progress)
    data.save(work / "data.npz")
    plot_dataset(data, work / "data.png")
    summary = data.summary()
    say(f"{summary['samples']} samples, {summary['static_samples']} static, tracking RMS "
        f"{summary['tracking_rms_rad']:.3g} rad; training TS-PENN ({s.epochs} epochs)")
    tc = train.TrainConfig(epochs=s.epochs, static_epochs=s.epochs,
                           refine_epochs=s.epochs, seed=s.seed, learning_rate=s.learning_rate,
                           refine_learning_rate=s.refine_learning_rate)
    result = train.train(data, ModelConfig("tspenn", robot.dof), tc, out=work / "model",
                         progress=progress)
    # the model's lock file: the run's own lock (beside --out) already covers this folder
    _folders.drop_lock(work / "model")
    say(f"alpha {result.metrics['alpha']:g}, test torque error "
        f"{result.metrics['test_error_percent']:.3f} %; training TS-PENN with the chain "
        f"mass model ({robot.name}'s kinematics)")
    chain = train.train(data, train.chain_config(ModelConfig("tspenn", robot.dof), robot),
                        tc, out=work / "chain", progress=progress)
    _folders.drop_lock(work / "chain")
    say(f"chain: test torque error {chain.metrics['test_error_percent']:.3f} %, trained in "
        f"{chain.metrics['train_seconds']:.1f} s; evaluating both on unseen motion")
    seed = s.seed + EVAL_SEED_OFFSET
    ref = sim.random_trajectories(robot, 1, s.eval_seconds, "sinusoid", seed=seed)
    unseen = sim.simulate(robot, ref, s.eval_seconds, s.rate, seed=seed)
    scores = evaluate(result.model, unseen)
    chain_scores = evaluate(chain.model, unseen)
    plot_latents(result.model, unseen, work / "latents.png")
    plot_latents(chain.model, unseen, work / "latents-chain.png")
    models = {"TS-PENN": result.model, "TS-PENN chain": chain.model}
    backends = {}

    def dynamics(model):
        found, backends[next(k for k, m in models.items() if m is model)] = \
            controller_dynamics(model)
        return found

    tracking = compare_tracking(robot, models, seconds=s.eval_seconds,
                                seed=s.seed + TRACKING_SEED_OFFSET, dynamics=dynamics)
    tracking["backends"] = backends
    report = {"data": summary, "training": result.metrics, "evaluation": scores,
              "chain": {"training": chain.metrics, "evaluation": chain_scores},
              "tracking": tracking}
    atomic_write_text(work / "summary.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(work / "report.md", _run_report(robot, data, report))
    return report


def _run_report(robot, data: Dataset, report: dict[str, Any]) -> str:
    s, m, e, tr = report["data"], report["training"], report["evaluation"], report["tracking"]
    c, ce = report["chain"]["training"], report["chain"]["evaluation"]
    lines = [
        f"# penndyn run: {robot.name}",
        "",
        "## Data",
        f"{s['samples']} samples at {s.get('rate_hz')} Hz in {s['trajectories']} trajectories "
        f"({s['duration_s']:.3g} s), {s['static_samples']} static; computed-torque tracking RMS "
        f"error {s['tracking_rms_rad']:.3g} rad.",
        "",
        "![data](data.png)",
        "",
        "## TS-PENN: the paper's networks and the chain mass model",
        "Both trained on the same samples with the same settings. The networks (the paper's "
        "TS-PENN) learn H, g and f from the data alone; the chain mass model knows "
        f"{robot.name}'s kinematics (joint placements and axes, as a URDF gives them) and "
        "learns the links' inertial parameters, armatures and friction (docs/models.md).",
        "",
        "| | networks | chain |",
        "|---|---|---|",
        f"| alpha | {m['alpha']:g} ({m['alpha_source']}) | {c['alpha']:g} ({c['alpha_source']}) |",
        f"| validation torque error % | {m['validation_error_percent']:.3f} | "
        f"{c['validation_error_percent']:.3f} |",
        f"| test torque error % | {m['test_error_percent']:.3f} | "
        f"{c['test_error_percent']:.3f} |",
        f"| unseen motion: torque error % | {e['torque_error_percent']:.3f} | "
        f"{ce['torque_error_percent']:.3f} |",
        f"| unseen motion: worst joint | {e['worst_joint']} | {ce['worst_joint']} |",
        f"| train s | {m['train_seconds']:.1f} | {c['train_seconds']:.1f} |",
        f"| optimizer steps | {m['optimizer_steps']} | {c['optimizer_steps']} "
        f"({'L-BFGS iterations' if c.get('chain_training') == 'regressor' else 'Adam'}) |",
        "",
        f"On {e['samples']} samples of unseen motion (100 ||tau_hat - tau_m|| / ||tau_m||, "
        "per joint on that joint's torque; MAE of each term):",
        "",
        "| joint | networks: torque error % | chain: torque error % | RMS tau_m (N m) |",
        "|---|---|---|---|",
        *[f"| {j} | {err:.3f} | {cerr:.3f} | {rms:.4g} |" for j, (err, cerr, rms) in
          enumerate(zip(e["torque_error_percent_per_joint"],
                        ce["torque_error_percent_per_joint"], e["rms_tau_m_per_joint"],
                        strict=True))],
        "",
        "| term | networks: MAE (N m) | chain: MAE (N m) |",
        "|---|---|---|",
        *[f"| {k} | {v:.4g} | {ce['mae'][k]:.4g} |" for k, v in e["mae"].items()],
        "",
        "Networks: ![latents](latents.png)",
        "",
        "Chain: ![latents of the chain](latents-chain.png)",
        "",
        "## Closed-loop tracking",
        "Computed torque with each model's dynamics on an unseen reference; a step is one "
        "controller update from Python (the model's torque through the named backend).",
        "",
        "| controller | RMS error (rad) | step (us) | torque through |",
        "|---|---|---|---|",
        *[f"| {k} | {v['tracking_rms_rad']:.4g} | {v['step_us']:.1f} | "
          f"{tr.get('backends', {}).get(k, '-')} |" for k, v in tr["results"].items()],
        "",
    ]
    return "\n".join(lines)
