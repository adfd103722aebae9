"""Sub-commands for deployment: export (C code) and latency (measured on simulated boards)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from penndyn import train
from penndyn._io import atomic_write_text
from penndyn.cli._args import count, output_file
from penndyn.cli._learn import write_json
from penndyn.data import Dataset
from penndyn.errors import PenndynError

TARGET_HELP = "arduino-mega, mkr1000, stm32f4, rpi-zero"


def add_parsers(sub) -> None:
    p = sub.add_parser("export", help="generate self-contained C for a trained model, or "
                       "an ONNX graph of its torque")
    p.add_argument("model", type=Path, help="model folder")
    p.add_argument("--format", choices=("files", "arduino", "platformio", "cmake", "onnx"),
                   default="files",
                   help="files: the C sources for --target; arduino, platformio: a library "
                   "with an example; cmake: an STM32F4 project (QEMU-runnable); onnx: the "
                   "torque as an ONNX graph (--out FILE.onnx), checked with onnxruntime")
    p.add_argument("--target", help=f"{TARGET_HELP} or host (C formats)")
    p.add_argument("--int8", action="store_true", help="int8 networks (needs --data)")
    p.add_argument("--data", type=Path, help="calibration data set (.npz), e.g. the training "
                   "set")
    p.add_argument("--out", type=Path, required=True, help="output folder (onnx: file)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--json", type=output_file, metavar="FILE")
    p.set_defaults(handler=cmd_export)

    p = sub.add_parser("latency", help="measure a model's torque on simulated boards, or fit "
                       "the per-target latency models")
    p.add_argument("model", type=Path, nargs="?", help="model folder (omit with --fit)")
    p.add_argument("--target", default="all", help=f"{TARGET_HELP} or all")
    p.add_argument("--int8", action="store_true", help="int8 networks (needs --data)")
    p.add_argument("--data", type=Path, help="calibration data set (.npz)")
    p.add_argument("--reps", type=count(1), default=3, help="runs in the differenced build")
    p.add_argument("--fit", action="store_true", help="measure a grid of PENNs and fit the "
                   "latency models (writes --fit-out)")
    p.add_argument("--fit-out", type=Path,
                   default=Path("src/penndyn/embedded/latency_models.json"))
    p.add_argument("--json", type=output_file, metavar="FILE")
    p.set_defaults(handler=cmd_latency)


def _targets(text: str) -> list[str]:
    from penndyn.embedded import TARGETS, get_target  # noqa: PLC0415

    if text == "all":
        return list(TARGETS)
    names = text.split(",")
    for name in names:
        get_target(name)
    return names


def _calibration(args, model):
    if not args.int8:
        return None
    if args.data is None:
        raise PenndynError("--int8 needs --data DATA.npz to calibrate the activations")
    data = Dataset.load(args.data)
    if data.dof != model.config.dof:
        raise PenndynError(f"--data has {data.dof} joints, the model {model.config.dof}")
    return data.q, data.qd


def cmd_export(args: argparse.Namespace) -> int:
    from penndyn.embedded import HOST, export, export_onnx, get_target  # noqa: PLC0415

    if args.format == "onnx":
        if args.int8 or args.target:
            raise PenndynError("--format onnx writes the float32 torque for any machine; "
                               "drop --int8 and --target")
        model = train.load_model(args.model)
        info = export_onnx(model, args.out, force=args.force)
        print(f"{args.out}: ONNX opset {info['opset']}, {info['nodes']} nodes, "
              f"{info['bytes']} bytes; inputs q, qd, qdd (batch, {model.config.dof}) float32, "
              f"output tau; onnxruntime vs torch on {info['checked_states']} states: "
              f"{info['max_relative_error']:.1e} relative")
        write_json(args.json, info)
        return 0
    if not args.target:
        raise PenndynError(f"--target is required for C ({TARGET_HELP} or host)")
    if args.target != HOST:
        get_target(args.target)
    model = train.load_model(args.model)
    info = export(model, args.target, args.out, int8=args.int8,
                  calibration=_calibration(args, model), force=args.force, fmt=args.format)
    measured = info.get("measured")
    if measured:
        print(f"measured on the simulated {args.target}: {measured['latency_ms']:.3f} ms per "
              f"torque, {measured['flash_bytes']} bytes of flash, {measured['sram_bytes']} "
              "bytes of SRAM (in the README)")
    kind = "int8" if args.int8 else "float32"
    print(f"{args.out}: {args.format}, {kind} torque for {args.target}, "
          f"{info['macs']} MACs, {info['constant_bytes']} bytes of constants, "
          f"{info['buffer_bytes']} bytes of buffers; entry point {info['entry_point']}")
    write_json(args.json, info)
    return 0


def _show_fit(event) -> None:
    r = event.info.get("row")
    if r is not None:
        print(f"  {r['target']:<13} {'int8' if r['int8'] else 'float32':<8} {r['dof']}-DoF "
              f"{'x'.join(map(str, r['hidden'])):<12} {r['latency_ms']:10.3f} ms", flush=True)


def cmd_latency(args: argparse.Namespace) -> int:
    from penndyn.embedded import fit_latency_models, measure_targets  # noqa: PLC0415

    targets = _targets(args.target)
    if args.fit:
        models, rows = fit_latency_models(
            targets, progress=_show_fit)
        payload = {"models": [m.to_dict() for m in models], "measurements": rows}
        atomic_write_text(args.fit_out, json.dumps(payload, indent=1) + "\n")
        for m in models:
            print(f"{m.target:<13} {'int8' if m.int8 else 'float32':<8} cycles = {m.c0:.0f} + "
                  f"{m.c_mac:.2f} MAC + {m.c_neuron:.1f} neuron (max error "
                  f"{100 * m.max_relative_error:.1f} % on {m.points} points); eq. 16 gamma "
                  f"{m.gamma:.2f}")
        print(f"written to {args.fit_out}")
        write_json(args.json, payload)
        return 0
    if args.model is None:
        raise PenndynError("give a model folder, or --fit")
    model = train.load_model(args.model)
    calibration = _calibration(args, model)
    print(f"{args.model} ({'int8' if args.int8 else 'float32'}), one torque evaluation:")
    print(f"  {'target':<13} {'cycles':>12} {'kind':<6} {'ms':>9} {'eq.16 ms':>9} "
          f"{'flash B':>8} {'SRAM B':>7} fits  <=5ms")

    def show(event) -> None:
        if event.state != "running":
            return
        r = event.info["row"]
        eq16 = r["eq16_ms"]
        print(f"  {r['target']:<13} {r['cycles']:>12.0f} "
              f"{'exact' if r['cycles_exact'] else 'est.':<6} {r['latency_ms']:>9.3f} "
              f"{'-' if eq16 is None else f'{eq16:.3f}':>9} {r['flash_bytes']:>8} "
              f"{r['sram_bytes']:>7} {'yes' if r['fits'] else 'no':<5} "
              f"{'yes' if r['latency_ms'] <= 5 else 'no'}", flush=True)

    rows = measure_targets(model, targets, args.int8, calibration, reps=args.reps,
                           progress=show)
    print("cycles: exact (simavr) or estimated from QEMU's exact instruction counts with the "
          "core's instruction timings; see the assumptions in --json")
    write_json(args.json, rows)
    return 0
