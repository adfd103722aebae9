"""Fig. 6 of the paper: (a) the accuracy cost of int8 quantization for 3-, 5- and 7-DoF
PENNs (4 x 64; the paper's alpha = 400 is for its arms: on penndyn's robot-friction,
whose torques are a few N m, a PENN at alpha 400 does not train (79 % error), so alpha is
the data-chosen one, ``train``'s default); (b) latency and memory of the 3-DoF model on the four
boards, measured in simulators (simavr cycles, QEMU instruction counts) beside the
paper's eq. 16 estimate.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from penndyn import sim
from penndyn._plotting import pyplot, save_png
from penndyn.embedded import (
    TARGETS,
    HostTorque,
    architecture_cost,
    check_fits,
    generate,
    get_target,
    load_latency_models,
    measure,
    measure_reps,
)
from penndyn.metrics import torque_error_percent
from penndyn.models import ModelConfig, NumpyTorque
from penndyn.quant import int8_torque, quantize
from penndyn.reproduce._common import Budget, training_data, write_outputs
from penndyn.robots import load
from penndyn.train import TrainConfig, load_model, train

ROBOTS = {3: "robot-friction", 5: "robot-5dof", 7: "robot-7dof"}
ALPHA = "scalar"
PAPER_LOSS = (0.95, 1.48)  # percentage points, the paper's Fig. 6a range
TARGET_LOSS = 0.5  # penndyn's bar (percentage points)
DEADLINE_MS = 5.0
STM32_TARGET_MS = 1.0


def _budget(quick: bool) -> Budget:
    if quick:
        return Budget.quick()
    return Budget(trajectories=16, seconds=20.0, rate=50.0, epochs=200, static_epochs=0,
                  eval_seconds=30.0)


def reproduce_fig6(out: Path, quick: bool = False, seed: int = 0, progress: bool = False,
                   threads: int = 2, targets: tuple[str, ...] = tuple(TARGETS)) -> dict:
    """Fig. 6 into ``out`` (fig6.{md,csv,json,png}, the models under ``models/``): part
    (a) trains a PENN per DoF (a model an interrupted run trained is reused) and measures
    its int8 degradation on unseen motion; part (b) measures the 3-DoF model on each of
    ``targets`` in both modes. ``progress``: a line per step on stdout."""
    start = time.time()
    budget = _budget(quick)
    hidden = (16, 16) if quick else (64, 64, 64, 64)
    say = (lambda s: print(f"fig6: {s}", flush=True)) if progress else (lambda s: None)
    part_a, models = [], {}
    for dof, name in ROBOTS.items():
        say(f"training a {dof}-DoF PENN {'x'.join(map(str, hidden))} (alpha {ALPHA}) on "
            f"{name}")
        row, models[dof] = _int8_degradation(out, dof, name, hidden, budget, seed, threads)
        part_a.append(row)
        say(f"{dof}-DoF: float {row['float_error_percent']:.3f} %, int8 "
            f"{row['int8_error_percent']:.3f} % ({row['degradation_pp']:+.3f} pp)")
    model3, data3 = models[3]
    fitted = load_latency_models()
    part_b = []
    for name in targets:
        for int8 in (True, False):
            part_b.append(_board_row(model3, (data3.q, data3.qd), name, int8, fitted))
            row = part_b[-1]
            say(f"{name} {row['mode']}: " + (f"{row['latency_ms']:.3f} ms" if "latency_ms" in row
                                             else row["error"]))
    payload = {"fig6a": part_a, "fig6b": part_b,
               "summary": {**_summary(part_a, part_b, model3), "quick": quick,
                           "seconds": time.time() - start}}
    _plot(part_a, part_b, out / "fig6.png")
    rows = [{"part": "a", **r} for r in part_a] + [{"part": "b", **r} for r in part_b]
    keys = list(dict.fromkeys(k for r in rows for k in r))
    rows = [{k: r.get(k, "") for k in keys} for r in rows]
    write_outputs(out, "fig6", payload, rows, _markdown(payload, hidden))
    return payload


def _int8_degradation(out: Path, dof: int, name: str, hidden, budget: Budget, seed: int,
                      threads: int):
    """Part (a) for one robot: (its row, (the float model, its training data))."""
    data = training_data(name, budget, seed)
    config = ModelConfig("penn", dof, hidden, friction_hidden=(32, 32, 32))
    folder = out / "models" / f"penn-{dof}dof"
    if (folder / "metrics.json").exists():  # trained by an earlier, interrupted run
        model = load_model(folder)
    else:
        model = train(data, config, TrainConfig(epochs=budget.epochs, seed=seed,
                                                threads=threads),
                      out=folder, alpha=ALPHA).model
    robot = load(name)
    refs = sim.random_trajectories(robot, 2, budget.eval_seconds, "mixed", seed + 1000)
    test = sim.simulate(robot, refs, budget.eval_seconds, budget.rate, seed=seed + 1000)
    qm = quantize(model, data.q, data.qd)
    tau_float = NumpyTorque(model)(test.q, test.qd, test.qdd)
    tau_int8 = int8_torque(qm, test.q, test.qd, test.qdd)
    host = HostTorque(generate(model, True, (data.q, data.qd)), dof)
    tau_c = host(test.q[:500], test.qd[:500], test.qdd[:500])
    e_float = torque_error_percent(tau_float, test.tau_m)
    e_int8 = torque_error_percent(tau_int8, test.tau_m)
    row = {"dof": dof, "robot": name, "samples": len(test.q), "alpha": model.config.alpha,
           "float_error_percent": e_float, "int8_error_percent": e_int8,
           "degradation_pp": e_int8 - e_float,
           "int8_vs_float_percent": torque_error_percent(tau_int8, tau_float),
           "c_bit_exact": bool(np.array_equal(tau_c, tau_int8[:500]))}
    return row, (model, data)


def _board_row(model, calibration, name: str, int8: bool, fitted) -> dict[str, Any]:
    """Part (b) for one board and mode: the measured latency and memory beside eq. 16 and
    the fitted latency model; a board that cannot hold the model is a row with its error."""
    target = get_target(name)
    sources = generate(model, int8, calibration)
    row: dict[str, Any] = {"target": name, "board": target.board,
                           "clock_mhz": target.clock_hz / 1e6,
                           "mode": "int8" if int8 else "float32"}
    try:
        check_fits(sources, name)
        m = measure(sources, target, reps=measure_reps(target, int8))
    except Exception as exc:  # noqa: BLE001 - a board that cannot hold it is a row
        row.update({"error": str(exc), "fits": False})
        return row
    lm = fitted.get((name, int8))
    row.update({
        "cycles": m.cycles, "cycles_exact": m.cycles_exact,
        "instructions": m.instructions, "latency_ms": m.latency_ms,
        "flash_bytes": m.flash_bytes, "sram_bytes": m.sram_bytes, "fits": m.fits,
        "meets_deadline": m.latency_ms <= DEADLINE_MS,
        "eq16_ms": None if lm is None else 1e3 * lm.eq16(model.config),
        "gamma": None if lm is None else lm.gamma,
        "latency_model_ms": None if lm is None else 1e3 * lm.estimate(model.config),
        "assumptions": m.assumptions,
    })
    return row


def _summary(part_a, part_b, model3) -> dict[str, Any]:
    """The figures against the paper's and penndyn's bars."""
    stm = next((r for r in part_b if r["target"] == "stm32f4" and r["mode"] == "int8"
                and "latency_ms" in r), None)
    losses = [r["degradation_pp"] for r in part_a]
    return {
        "max_degradation_pp": max(losses),
        "degradation_target_pp": TARGET_LOSS,
        "degradation_met": max(losses) <= TARGET_LOSS,
        "paper_degradation_pp": PAPER_LOSS,
        "stm32f4_int8_ms": None if stm is None else stm["latency_ms"],
        "stm32f4_target_ms": STM32_TARGET_MS,
        "stm32f4_met": None if stm is None else stm["latency_ms"] <= STM32_TARGET_MS,
        "paper_stm32f4_ms": {"after search": 4.98, "before search": 8.58},
        "macs": architecture_cost(model3.config)[0],
    }


def _markdown(p: dict, hidden) -> str:
    s = p["summary"]
    arch = "x".join(map(str, hidden))
    lines = ["# Fig. 6: int8 accuracy and embedded latency", "",
             f"## (a) int8 degradation, PENN {arch}, data-chosen alpha", "",
             "| DoF | robot | float error % | int8 error % | degradation (pp) | "
             "C == numpy int8 |", "|---|---|---|---|---|---|"]
    for r in p["fig6a"]:
        lines.append(f"| {r['dof']} (alpha {r['alpha']:g}) | {r['robot']} | "
                     f"{r['float_error_percent']:.3f} | "
                     f"{r['int8_error_percent']:.3f} | {r['degradation_pp']:+.3f} | "
                     f"{'yes' if r['c_bit_exact'] else 'NO'} |")
    verdict = "met" if s["degradation_met"] else "MISSED"
    lines += ["", f"Largest degradation {s['max_degradation_pp']:+.3f} pp; penndyn's bar "
              f"{TARGET_LOSS} pp: {verdict} (the paper: {PAPER_LOSS[0]}-{PAPER_LOSS[1]} pp).",
              "", f"## (b) the 3-DoF model on the boards (deadline {DEADLINE_MS:g} ms)", "",
              "| board | MHz | mode | cycles | ms | eq. 16 ms | flash B | SRAM B | fits | "
              "<= 5 ms |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in p["fig6b"]:
        if "error" in r:
            lines.append(f"| {r['board']} | {r['clock_mhz']:g} | {r['mode']} | - | - | - | - "
                         f"| - | no | - |")
            continue
        kind = "exact" if r["cycles_exact"] else "est."
        eq16 = "-" if r["eq16_ms"] is None else f"{r['eq16_ms']:.3f}"
        lines.append(f"| {r['board']} | {r['clock_mhz']:g} | {r['mode']} | {r['cycles']:.0f} "
                     f"({kind}) | {r['latency_ms']:.3f} | {eq16} | {r['flash_bytes']} | "
                     f"{r['sram_bytes']} | {'yes' if r['fits'] else 'no'} | "
                     f"{'yes' if r['meets_deadline'] else 'no'} |")
    if s["stm32f4_int8_ms"] is not None:
        verdict = "met" if s["stm32f4_met"] else "MISSED"
        lines += ["", f"STM32F4 int8 torque: {s['stm32f4_int8_ms']:.3f} ms at 168 MHz "
                  f"(estimated from exact instruction counts); target <= "
                  f"{STM32_TARGET_MS:g} ms: {verdict}. The paper: 4.98 ms after its search, "
                  "8.58 ms before."]
    lines += ["", "Cycles: exact on AVR (simavr); elsewhere QEMU's exact instruction counts "
              "times the core's published timings (assumptions per row in fig6.json). "
              "eq. 16 = gamma * MACs / f with gamma fitted per target "
              "(penndyn/embedded/latency_models.json).", "", "![fig6](fig6.png)", ""]
    return "\n".join(lines)


def _plot(part_a, part_b, path: Path) -> None:
    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    dofs = [r["dof"] for r in part_a]
    x = np.arange(len(dofs))
    ax1.bar(x - 0.2, [r["float_error_percent"] for r in part_a], 0.4, label="float32")
    ax1.bar(x + 0.2, [r["int8_error_percent"] for r in part_a], 0.4, label="int8")
    ax1.set_xticks(x, [f"{d}-DoF" for d in dofs])
    ax1.set_ylabel("torque error (%)")
    ax1.set_title("(a) int8 quantization")
    ax1.legend()
    rows = [r for r in part_b if "latency_ms" in r]
    labels = [f"{r['target']}\n{r['mode']}" for r in rows]
    xb = np.arange(len(rows))
    ax2.bar(xb, [r["latency_ms"] for r in rows], 0.6, label="measured")
    eq = [r["eq16_ms"] if r["eq16_ms"] is not None else np.nan for r in rows]
    ax2.plot(xb, eq, "k_", markersize=18, label="eq. 16 (fitted gamma)")
    ax2.axhline(DEADLINE_MS, color="r", ls="--", label="5 ms deadline")
    ax2.set_yscale("log")
    ax2.set_xticks(xb, labels, fontsize=7)
    ax2.set_ylabel("latency (ms)")
    ax2.set_title("(b) 3-DoF torque on the boards")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    save_png(fig, path)
