"""int8 quantization, the C generator (host build against Python references), and the
cross builds measured in simavr and QEMU."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import torch

from penndyn.cli import main
from penndyn.data import Dataset
from penndyn.embedded import (
    HostTorque,
    TargetError,
    architecture_cost,
    export,
    fit_latency,
    generate,
    get_target,
    load_latency_models,
    measure,
    random_model,
)
from penndyn.embedded._host import HOST_FLAGS, write_sources
from penndyn.embedded._targets import instruction_class
from penndyn.models import ModelConfig
from penndyn.quant import (
    QuantizationError,
    fixed_point,
    int8_friction,
    int8_gravity,
    int8_torque,
    quantize,
    requantize,
)
from penndyn.quant import _f32math as fm
from penndyn.train import save_model

CONFIGS = [
    ModelConfig("lnn", 3, (32, 24)),
    ModelConfig("penn", 3, (32, 32), friction_hidden=(16,), alpha=400.0),
    ModelConfig("tspenn", 7, (24, 16), gravity_hidden=(16,), friction_hidden=(8, 8),
                alpha=10.0),
    ModelConfig("penn", 5, (16, 16), friction_hidden=(8,), activation="softplus", alpha=2.0),
    # per-joint scaling (k spans 1000x, as on the UR5) and input normalization
    ModelConfig("tspenn", 4, (24, 16), gravity_hidden=(16,), friction_hidden=(8,), alpha=3.0,
                joint_scale=(0.05, 0.3, 2.0, 33.0), q_mean=(0.1, -0.2, 0.0, 0.4),
                q_std=(1.2, 1.5, 1.4, 1.3), qd_std=(1.5, 1.2, 2.0, 1.4), mass_input_std=0.6),
    # the structured friction head, alone and beside the network (with per-joint scaling)
    ModelConfig("penn", 3, (16, 16), friction_head="structured", alpha=5.0),
    ModelConfig("tspenn", 4, (16, 16), gravity_hidden=(8,), friction_hidden=(8,), alpha=3.0,
                friction_head="structured+network", joint_scale=(0.2, 1.0, 3.0, 9.0)),
]
CONFIG_IDS = [f"{c.kind}-{c.dof}-{c.activation}" + ("-scaled" if c.joint_scale else "")
              + ("-" + c.friction_head if c.friction_head != "network" else "")
              for c in CONFIGS]


def model_for(config, seed):
    """A random model whose structured friction head (if any) is random too, with a
    Coulomb step over a few hundredths of a rad/s that the test states cross."""
    model, calib = random_model(config, seed=seed)
    if model.friction_head is not None:
        gen = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for p in model.friction_head.parameters():
                p.add_(0.5 * torch.randn(p.shape, generator=gen))
            model.friction_head.log_coulomb_velocity.fill_(float(np.log(0.03)))
    return model, calib


def states(dof, count=64, seed=1):
    rng = np.random.default_rng(seed)
    return (rng.uniform(-2.5, 2.5, (count, dof)), rng.normal(0, 1.5, (count, dof)),
            rng.normal(0, 3.0, (count, dof)))


def float64_torque(model, q, qd, qdd):
    m64 = model.double()
    with torch.no_grad():
        tau = m64.torque(*(torch.as_tensor(v, dtype=torch.float64) for v in (q, qd, qdd)))
    model.float()
    return tau.numpy()


# -- float32 math and fixed point -----------------------------------------------------------
def test_f32_math_matches_float64_references():
    x = np.linspace(-30, 30, 20001).astype(np.float32)
    x64 = x.astype(np.float64)
    assert np.max(np.abs(fm.exp(x[x < 20]) / np.exp(x64[x < 20]) - 1)) < 1e-6
    assert np.max(np.abs(fm.softplus(x) - np.logaddexp(0, x64)) / (1 + np.abs(x64))) < 1e-6
    assert np.max(np.abs(fm.sigmoid(x) - 1 / (1 + np.exp(-x64)))) < 1e-7
    assert np.max(np.abs(fm.tanh(x) - np.tanh(x64)) / np.maximum(np.abs(np.tanh(x64)), 1e-3)
                  ) < 1e-5


def test_fixed_point_requantization_is_within_one_step():
    rng = np.random.default_rng(0)
    mults = 10.0 ** rng.uniform(-9, 3, 200)
    m, s = fixed_point(mults)
    assert np.all((m >= 2**29) & (m < 2**31))
    x = rng.integers(-2**24, 2**24, 200)
    exact = x * mults
    got = requantize(x, m, s)
    ok = np.abs(exact) < 2**31 - 1
    # a rounding high multiply, then a rounding shift: within one step of the exact value
    assert np.all(np.abs(got[ok] - exact[ok]) <= 1.0 + np.abs(exact[ok]) * 2e-9)
    assert np.mean(np.abs(got[ok] - exact[ok]) <= 0.5 + 1e-9) > 0.7
    with pytest.raises(QuantizationError):
        fixed_point([np.inf])


# -- quantization accuracy ------------------------------------------------------------------
@pytest.mark.parametrize("config", CONFIGS, ids=CONFIG_IDS)
def test_int8_torque_is_close_to_float(config):
    model, _ = model_for(config, seed=2)
    q, qd, qdd = states(config.dof, 2000)
    qm = quantize(model, q, qd)
    ref = float64_torque(model, q[:300], qd[:300], qdd[:300])
    got = int8_torque(qm, q[:300], qd[:300], qdd[:300])
    error = np.linalg.norm(got - ref) / np.linalg.norm(ref)
    assert error < 0.035, error


def test_int16_inputs_and_row_normalized_derivative_passes_cut_the_int8_error(monkeypatch):
    """Against the plain scheme (int8 network inputs at 127 levels, derivative passes on
    fixed scales), the int16 inputs and the per-sample normalization of the tangent and
    cotangent give a smaller int8 torque error on every configuration, a third smaller on
    average (measured: 0.50-0.90 of the plain error)."""
    import penndyn.quant._int8 as q8

    ratios = []
    for config in CONFIGS:
        model, _ = model_for(config, seed=2)
        q, qd, qdd = states(config.dof, 2000)
        ref = float64_torque(model, q[:300], qd[:300], qdd[:300])
        errors = []
        for row_normalized, levels in ((False, 127.0), (True, 32767.0)):
            monkeypatch.setattr(q8, "ROW_NORMALIZED", row_normalized)
            monkeypatch.setattr(q8, "INPUT_LEVELS", levels)
            qm = quantize(model, q, qd)
            assert qm.mass.row_normalized == row_normalized
            assert qm.mass.input_levels == levels
            got = int8_torque(qm, q[:300], qd[:300], qdd[:300])
            errors.append(np.linalg.norm(got - ref) / np.linalg.norm(ref))
        assert errors[1] < errors[0], (config, errors)
        ratios.append(errors[1] / errors[0])
    assert np.mean(ratios) < 0.75, ratios


def test_quantize_rejects_nonfinite_weights_and_bad_calibration():
    model, (q, qd) = random_model(CONFIGS[1])
    with pytest.raises(QuantizationError, match="calibration"):
        quantize(model, q[:, :2], qd[:, :2])
    with torch.no_grad():
        model.mass_net.layers[0].weight[0, 0] = float("nan")
    with pytest.raises(QuantizationError, match="non-finite"):
        quantize(model, q, qd)
    with pytest.raises(QuantizationError, match="NaN"):
        generate(model)


# -- host C -----------------------------------------------------------------------------------
@pytest.mark.parametrize("config", CONFIGS, ids=CONFIG_IDS)
def test_float32_c_matches_float64_model(config):
    model, _ = model_for(config, seed=3)
    q, qd, qdd = states(config.dof, 200)
    ref = float64_torque(model, q, qd, qdd)
    got = HostTorque(generate(model), config.dof)(q, qd, qdd).astype(np.float64)
    per_sample = np.linalg.norm(got - ref, axis=1) / np.linalg.norm(ref, axis=1)
    assert np.max(per_sample) < 1e-5, np.max(per_sample)


@pytest.mark.parametrize("config", CONFIGS, ids=CONFIG_IDS)
def test_gravity_and_friction_entry_points(config):
    """penndyn_gravity and penndyn_friction: float32 C within 1e-5 of the float64 model's
    g(q) and f(qd); int8 C bit-exact with the numpy references int8_gravity and
    int8_friction (zero friction for LNN)."""
    model, calib = model_for(config, seed=6)
    q, qd, _ = states(config.dof, 300, seed=8)
    m64 = model.double()
    with torch.no_grad():
        g_ref = m64.gravity(torch.as_tensor(q)).numpy()
        f_ref = m64.friction(torch.as_tensor(qd)).numpy()
    model.float()
    host = HostTorque(generate(model), config.dof)
    g, f = host.gravity(q).astype(np.float64), host.friction(qd).astype(np.float64)
    assert np.linalg.norm(g - g_ref) <= 1e-5 * np.linalg.norm(g_ref)
    if config.kind == "lnn":
        assert np.all(f == 0) and np.all(f_ref == 0)
    else:
        assert np.linalg.norm(f - f_ref) <= 1e-5 * np.linalg.norm(f_ref)
    qm = quantize(model, *calib)
    host8 = HostTorque(generate(model, int8=True, calibration=calib), config.dof)
    np.testing.assert_array_equal(host8.gravity(q), int8_gravity(qm, q))
    np.testing.assert_array_equal(host8.friction(qd), int8_friction(qm, qd))
    # one state in, one state out, the same as its row of the batch
    np.testing.assert_array_equal(host.gravity(q[4]), host.gravity(q)[4])


@pytest.mark.parametrize("config", [CONFIGS[1], CONFIGS[4]], ids=[CONFIG_IDS[1], CONFIG_IDS[4]])
def test_fast_host_build_as_a_controller(config):
    """host_dynamics (vectorized build, sums reassociated): float64 in and out, within
    1e-5 of the float64 model on one state and on a batch; a NaN state is refused."""
    from penndyn.embedded import host_dynamics
    from penndyn.errors import PenndynError

    model, _ = model_for(config, seed=3)
    q, qd, qdd = states(config.dof, 50)
    ref = float64_torque(model, q, qd, qdd)
    dyn = host_dynamics(model)
    batch = dyn(q, qd, qdd)
    assert batch.dtype == np.float64 and batch.shape == q.shape
    one = dyn(q[:1], qd[:1], qdd[:1])
    assert one.shape == (1, config.dof)
    np.testing.assert_allclose(dyn(q[3], qd[3], qdd[3]), batch[3], rtol=1e-6, atol=1e-6)
    for got, want in ((batch, ref), (one, ref[:1])):
        per_sample = np.linalg.norm(got - want, axis=1) / np.linalg.norm(want, axis=1)
        assert np.max(per_sample) < 1e-5
    bad = q[:1].copy()
    bad[0, 0] = np.nan
    with pytest.raises(PenndynError, match="NaN or inf"):
        dyn(bad, qd[:1], qdd[:1])
    with pytest.raises(PenndynError, match="one state of"):
        dyn.host.one(q[0, :-1], qd[0], qdd[0])


@pytest.mark.parametrize("config", CONFIGS, ids=CONFIG_IDS)
def test_int8_c_is_bit_exact_with_numpy_reference(config):
    model, _ = model_for(config, seed=4)
    q, qd, qdd = states(config.dof, 1000, seed=5)
    qm = quantize(model, q, qd)
    sources = generate(model, True, (q, qd))
    got = HostTorque(sources, config.dof)(q[:300], qd[:300], qdd[:300])
    ref = int8_torque(qm, q[:300], qd[:300], qdd[:300])
    assert got.dtype == ref.dtype == np.float32
    assert np.array_equal(got.view(np.int32), ref.view(np.int32))
    # out-of-range states saturate rather than wrap: still bit-exact
    big = (q[:20] * 5, qd[:20] * 5, qdd[:20] * 5)
    assert np.array_equal(HostTorque(sources, config.dof)(*big).view(np.int32),
                          int8_torque(qm, *big).view(np.int32))


def test_generated_c_links_to_nothing_and_keeps_weights_in_rom(tmp_path):
    """No libc, no libm, no malloc: the compiled model object has no undefined symbol."""
    model, calib = random_model(CONFIGS[1])
    for int8 in (False, True):
        s = generate(model, int8, calib)
        folder = tmp_path / str(int8)
        write_sources(s, folder)
        obj = folder / "model.o"
        subprocess.run(["gcc", *HOST_FLAGS, "-c", "-o", str(obj),
                        str(folder / "penndyn_model.c")], check=True)
        undefined = subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True,
                                   check=True).stdout.split()
        assert undefined == []
        assert "static PD_ROM" in s.files["penndyn_model.c"]
        assert s.macs == architecture_cost(model.config)[0]


# -- export -----------------------------------------------------------------------------------
def test_export_writes_a_folder_and_refuses_bad_input(tmp_path, capsys):
    model, (q, qd) = random_model(CONFIGS[1])
    folder = save_model(model, tmp_path / "model")
    out = tmp_path / "c"
    assert main(["export", str(folder), "--target", "stm32f4", "--out", str(out)]) == 0
    info = json.loads((out / "export.json").read_text())
    assert {"penndyn_model.c", "penndyn_model.h", "penndyn_rt.h"} <= {p.name for p in
                                                                       out.iterdir()}
    assert info["macs"] == architecture_cost(model.config)[0]
    capsys.readouterr()
    assert main(["export", str(folder), "--target", "stm32f4", "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["export", str(folder), "--target", "esp32", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "unknown target 'esp32'" in err and "stm32f4" in err and "arduino-mega" in err
    assert main(["export", str(folder), "--target", "stm32f4", "--int8",
                 "--out", str(tmp_path / "y")]) == 2
    assert "--data" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()


def test_export_refuses_a_model_too_large_and_leaves_nothing(tmp_path):
    big, _ = random_model(ModelConfig("penn", 3, (128, 128, 128), friction_hidden=(32,)))
    with pytest.raises(TargetError, match="does not fit the Arduino Mega"):
        export(big, "arduino-mega", tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


# -- latency models ---------------------------------------------------------------------------
def test_latency_fit_recovers_a_linear_cost_and_shipped_models_load():
    configs = [ModelConfig("penn", d, h, friction_hidden=(16, 16)) for d in (3, 7)
               for h in ((16,), (32, 32), (64, 64, 64))]
    cycles = [500 + 3 * architecture_cost(c)[0] + 40 * architecture_cost(c)[1] for c in configs]
    lm = fit_latency("stm32f4", True, configs, cycles)
    assert lm.c_mac == pytest.approx(3) and lm.c_neuron == pytest.approx(40)
    assert lm.max_relative_error < 1e-9
    shipped = load_latency_models()
    assert {("stm32f4", True), ("arduino-mega", True), ("mkr1000", False)} <= set(shipped)
    config = ModelConfig("penn", 3, (64, 64, 64, 64), friction_hidden=(16, 16))
    assert 0 < shipped[("stm32f4", True)].estimate(config) < shipped[("arduino-mega", True)
                                                                     ].estimate(config)


def test_instruction_classes():
    assert instruction_class("smlad r0, r1, r2, r0") == ("mul", 0)
    assert instruction_class("push {r4, r5, r6, lr}") == ("multiple", 4)
    assert instruction_class("ldmia.w sp!, {r4-r11, pc}") == ("multiple", 9)
    assert instruction_class("bne.n #0x100") == ("branch", 0)
    assert instruction_class("bl #0x200") == ("call", 0)
    assert instruction_class("bics r0, r1") == ("alu", 0)
    assert instruction_class("ldrb.w r3, [r2], #1") == ("load", 0)
    assert instruction_class("vdiv.f32 s0, s1, s2") == ("fdiv", 0)


# -- cross builds in simulators (toolchain) -----------------------------------------------------
SMALL = ModelConfig("penn", 3, (16, 16), friction_hidden=(8,), alpha=100.0)


@pytest.mark.toolchain
@pytest.mark.parametrize("target", ["arduino-mega", "mkr1000", "stm32f4", "rpi-zero"])
def test_measured_cost_is_repeatable_and_grows_with_the_model(toolchain, target):
    t = get_target(target)
    model, calib = random_model(SMALL)
    small = generate(model, True, calib)
    a = measure(small, t, reps=2)
    b = measure(small, t, reps=3)
    assert a.cycles > 0 and a.cycles == pytest.approx(b.cycles, rel=0.01)
    assert a.cycles_exact == (target == "arduino-mega")
    assert 0 < a.flash_bytes <= t.flash_bytes and 0 < a.sram_bytes <= t.sram_bytes and a.fits
    if not a.cycles_exact:
        assert a.instructions > 0 and a.cycles >= a.instructions
    bigger, calib = random_model(ModelConfig("penn", 3, (32, 32), friction_hidden=(8,)))
    big = measure(generate(bigger, True, calib), t, reps=2)
    # at least half a cycle per extra multiply-accumulate (SMLAD does two per cycle)
    assert big.cycles - a.cycles >= 0.5 * (big.macs - a.macs) > 0


@pytest.mark.toolchain
def test_avr_build_refuses_a_flash_pointer_read_as_ram(toolchain, tmp_path):
    """On the AVR a constant in flash read through a generic pointer reads RAM (the
    chain's gravity-vector bug): the target's flags make that conversion a build error."""
    source = tmp_path / "p.c"
    source.write_text("static const __flash float a[2] = {1.0f, 2.0f};\n"
                      "static float first(const float *p) { return p[0]; }\n"
                      "float use(void) { return first((const float *)a); }\n")
    flags = [*get_target("arduino-mega").cflags, "-std=gnu99", "-c", "-o", "/dev/null"]
    run = subprocess.run(["avr-gcc", *flags, str(source)], capture_output=True, text=True)
    assert run.returncode != 0 and "addr-space-convert" in run.stderr, run.stderr
    source.write_text(source.read_text().replace("const float *p", "const __flash float *p")
                      .replace("(const float *)a", "a"))
    run = subprocess.run(["avr-gcc", *flags, str(source)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


@pytest.mark.toolchain
def test_cortex_m4_build_uses_smlad(toolchain):
    model, calib = random_model(SMALL)
    m = measure(generate(model, True, calib), get_target("stm32f4"), reps=2)
    # Each SMLAD does two multiply-accumulates; the padded MAC count bounds them.
    assert m.classes["mul"] >= 0.45 * m.macs


@pytest.mark.toolchain
def test_latency_cli_prints_measurements(toolchain, tmp_path, capsys):
    model, _ = random_model(SMALL)
    folder = save_model(model, tmp_path / "model")
    out = tmp_path / "lat.json"
    assert main(["latency", str(folder), "--target", "stm32f4,arduino-mega", "--reps", "2",
                 "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["target"] for r in rows] == ["stm32f4", "arduino-mega"]
    assert all(r["latency_ms"] > 0 and r["eq16_ms"] > 0 for r in rows)
    assert "stm32f4" in capsys.readouterr().out


@pytest.mark.toolchain
@pytest.mark.parametrize("target", ["arduino-mega", "mkr1000", "stm32f4", "rpi-zero"])
def test_firmware_torque_equals_the_host_reference(toolchain, target):
    """The torque computed on the simulated board (its own instruction set: SMLAD on the
    Cortex-M4 and ARM1176, 8-bit AVR, soft float on the M0+) is read back and compared."""
    from penndyn.embedded._measure import bench_inputs

    model, calib = random_model(SMALL, seed=9)
    q, qd, qdd = bench_inputs(3)
    qm = quantize(model, *calib)
    m = measure(generate(model, True, calib), get_target(target), reps=2)
    assert np.array_equal(np.float32(m.result), int8_torque(qm, q, qd, qdd)[0])
    m = measure(generate(model), get_target(target), reps=2)
    ref = float64_torque(model, q[None].astype(float), qd[None].astype(float),
                         qdd[None].astype(float))[0]
    assert np.linalg.norm(np.float64(m.result) - ref) / np.linalg.norm(ref) < 1e-5


# -- ONNX ------------------------------------------------------------------------------------
@pytest.mark.parametrize("config", [CONFIGS[3], CONFIGS[6]], ids=[CONFIG_IDS[3], CONFIG_IDS[6]])
def test_onnx_torque_matches_the_float64_model(config, tmp_path):
    """The exported graph, run by onnxruntime on 1000 states, within 1e-5 (relative to the
    largest torque) of the float64 model; plain operators, a free batch size."""
    import onnxruntime

    from penndyn.embedded import export_onnx

    model, _ = model_for(config, seed=5)
    info = export_onnx(model, tmp_path / "m.onnx")
    assert info["max_relative_error"] <= 1e-5
    assert not {"Loop", "If", "Scan"} & set(info["operators"])  # straight-line graph
    session = onnxruntime.InferenceSession(str(tmp_path / "m.onnx"))
    q, qd, qdd = states(config.dof, count=1000, seed=9)
    got = session.run(None, {"q": q.astype(np.float32), "qd": qd.astype(np.float32),
                             "qdd": qdd.astype(np.float32)})[0]
    want = float64_torque(model, q, qd, qdd)
    assert got.shape == (1000, config.dof)
    assert np.max(np.abs(got - want)) <= 1e-5 * np.max(np.abs(want))
    one = session.run(None, {"q": q[:1].astype(np.float32), "qd": qd[:1].astype(np.float32),
                             "qdd": qdd[:1].astype(np.float32)})[0]
    np.testing.assert_allclose(one, got[:1], rtol=1e-6, atol=1e-6)


def test_onnx_export_cli_and_its_refusals(tmp_path, capsys):
    model, _ = model_for(CONFIGS[1], seed=2)
    folder = save_model(model, tmp_path / "model")
    out = tmp_path / "m.onnx"
    assert main(["export", str(folder), "--format", "onnx", "--out", str(out)]) == 0
    assert "onnxruntime vs torch on 1000 states" in capsys.readouterr().out
    first = out.read_bytes()
    for extra, message in ((["--out", str(out)], "exists; use --force"),
                           (["--out", str(tmp_path / "m.txt")], "named *.onnx"),
                           (["--out", str(tmp_path / "x.onnx"), "--int8"], "drop --int8"),
                           (["--out", str(tmp_path / "y.onnx"), "--format", "zip"],
                            "invalid choice")):
        assert main(["export", str(folder), "--format", "onnx", *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert out.read_bytes() == first
    assert not (tmp_path / "x.onnx").exists() and not (tmp_path / "m.txt").exists()
    # --force replaces penndyn's own file, and never a user's, nor one changed since
    assert main(["export", str(folder), "--format", "onnx", "--out", str(out), "--force"]) == 0
    capsys.readouterr()
    import onnx

    edited = onnx.load(str(out))
    edited.graph.name = "the user's"
    changed = tmp_path / "changed.onnx"
    changed.write_bytes(edited.SerializeToString())
    user = tmp_path / "user.onnx"
    user.write_bytes(b"the user's own network")
    for target in (user, changed):
        before = target.read_bytes()
        assert main(["export", str(folder), "--format", "onnx", "--out", str(target),
                     "--force"]) == 2
        err = capsys.readouterr().err
        assert "not an ONNX file penndyn wrote" in err and err.count("\n") == 1, err
        assert target.read_bytes() == before


# -- deployable projects -----------------------------------------------------------------------
def test_cmake_project_builds_and_runs_in_qemu(toolchain, tmp_path, capsys):
    """export --format cmake: cmake + arm-none-eabi-gcc build it, QEMU's netduinoplus2 runs
    it, and the torque it prints over the UART is the host reference (int8: bit for bit;
    float32: within 1e-5 of float64). QEMU has no DWT, so its cycle count is not used."""
    import shutil as sh

    from penndyn.embedded._host import run_tool
    from penndyn.embedded._projects import test_state

    if sh.which("cmake") is None:
        pytest.fail("cmake is needed to build the exported project")
    model, calib = random_model(SMALL, seed=9)
    q, qd, qdd = test_state(3)
    qm = quantize(model, *calib)
    for int8 in (True, False):
        out = tmp_path / f"proj{int8}"
        info = export(model, "stm32f4", out, int8=int8, calibration=calib, fmt="cmake")
        readme = (out / "README.md").read_text()
        assert "ms per torque" in readme and "cmake -S . -B build" in readme
        assert info["measured"]["flash_bytes"] > 0
        build = tmp_path / f"build{int8}"
        run_tool(["cmake", "-S", str(out), "-B", str(build), "-DPENNDYN_QEMU=ON"], "cmake")
        run_tool(["cmake", "--build", str(build)], "cmake build")
        proc = run_tool(["qemu-system-arm", "-M", "netduinoplus2", "-nographic", "-monitor",
                         "none", "-serial", "stdio", "-semihosting-config",
                         "enable=on,target=native", "-kernel", str(build / "penndyn_demo")],
                        "QEMU", timeout=1800)
        words = [line.split() for line in proc.stdout.splitlines() if line.startswith("tau ")]
        tau = np.array([np.frombuffer(int(w[2], 16).to_bytes(4, "little"), np.float32)[0]
                        for w in words])
        assert tau.shape == (3,)
        if int8:
            np.testing.assert_array_equal(tau, int8_torque(qm, q, qd, qdd)[0])
        else:
            ref = float64_torque(model, q[None].astype(float), qd[None].astype(float),
                                 qdd[None].astype(float))[0]
            assert np.linalg.norm(tau - ref) / np.linalg.norm(ref) < 1e-5
        assert "cycles 0" in proc.stdout  # the DWT counter that QEMU does not model


@pytest.mark.parametrize("fmt", ["arduino", "platformio"])
def test_arduino_and_platformio_libraries_compile(toolchain, fmt, tmp_path):
    """The library layouts, the .zip of the Arduino library, and the library's C compiled
    with avr-gcc for the Mega and arm-none-eabi-gcc for the MKR1000 (the sketches need the
    Arduino core, which is not here)."""
    import zipfile

    from penndyn.embedded._host import run_tool

    model, _ = random_model(SMALL, seed=3)
    for target, cc, flags in (("arduino-mega", "avr-gcc", ["-mmcu=atmega2560"]),
                              ("mkr1000", "arm-none-eabi-gcc", ["-mcpu=cortex-m0plus",
                                                                "-mthumb"])):
        out = tmp_path / f"{fmt}-{target}"
        export(model, target, out, fmt=fmt)
        for name in ("penndyn_model.c", "penndyn_model.h", "penndyn_rt.h"):
            assert (out / "src" / name).is_file()
        run_tool([cc, *flags, "-std=gnu99", "-O2", "-Wall", "-Werror", "-Wno-unused-function",
                  "-c", "-o", str(tmp_path / "m.o"), str(out / "src" / "penndyn_model.c")],
                 "library build")
        header = (out / "src" / "penndyn_model.h").read_text()
        assert 'extern "C"' in header and "penndyn_gravity" in header
        if fmt == "arduino":
            props = dict(line.split("=", 1) for line in
                         (out / "library.properties").read_text().splitlines() if line)
            assert props["name"] == "penndyn_model" and props["includes"] == "penndyn_model.h"
            sketch = out / "examples" / "penndyn_model_serial" / "penndyn_model_serial.ino"
            assert "penndyn_torque(q, qd, qdd, tau)" in sketch.read_text()
            with zipfile.ZipFile(out / "extras" / "penndyn_model.zip") as z:
                names = set(z.namelist())
                assert "penndyn_model/src/penndyn_model.c" in names
                assert (z.read("penndyn_model/src/penndyn_model.c")
                        == (out / "src" / "penndyn_model.c").read_bytes())
        else:
            meta = json.loads((out / "library.json").read_text())
            assert meta["name"] == "penndyn_model"
            ini = (out / "examples" / "serial" / "platformio.ini").read_text()
            assert "framework = arduino" in ini
        assert "ms per torque" in (out / "README.md").read_text()


ARDUINO_STUB = """// The few names of the Arduino core the sketch uses, declared (not the core
// itself): enough for avr-g++ to check the sketch's C++ and its calls into the C library.
#pragma once
struct SerialStub {
  void begin(unsigned long);
  int available();
  float parseFloat();
  void print(const char *);
  void print(char);
  void print(float, int);
  void println(const char *);
  void println(unsigned long);
};
extern SerialStub Serial;
unsigned long micros();
"""


def test_arduino_sketch_compiles_against_the_core_api(toolchain, tmp_path):
    """The example sketch, as C++ with avr-g++ for the Mega, against a declaration-only
    stub of the Arduino API it calls (Serial, micros); linked with the library's C but not
    with a core, so this checks the sketch's code and the extern "C" calls, not the core."""
    from penndyn.embedded._host import run_tool

    model, _ = random_model(SMALL, seed=3)
    out = tmp_path / "lib"
    export(model, "arduino-mega", out, fmt="arduino")
    (tmp_path / "Arduino.h").write_text(ARDUINO_STUB)
    sketch = out / "examples" / "penndyn_model_serial" / "penndyn_model_serial.ino"
    cpp = tmp_path / "sketch.cpp"
    cpp.write_text('#include <Arduino.h>\n' + sketch.read_text())
    flags = ["-mmcu=atmega2560", "-O2", "-Wall", "-Werror", "-Wno-unused-function"]
    run_tool(["avr-g++", *flags, "-I", str(tmp_path), "-I", str(out / "src"), "-c", "-o",
              str(tmp_path / "sketch.o"), str(cpp)], "avr-g++ build of the sketch")
    run_tool(["avr-gcc", *flags, "-std=gnu99", "-c", "-o", str(tmp_path / "lib.o"),
              str(out / "src" / "penndyn_model.c")], "avr-gcc build of the library")
    nm = run_tool(["avr-nm", str(tmp_path / "sketch.o")], "avr-nm").stdout
    assert " U penndyn_torque" in nm  # C linkage: the unmangled name the library defines
    assert " T penndyn_torque" in run_tool(["avr-nm", str(tmp_path / "lib.o")], "avr-nm").stdout


def test_export_refuses_a_format_for_the_wrong_target(tmp_path, capsys):
    model, _ = random_model(SMALL, seed=3)
    folder = save_model(model, tmp_path / "m")
    out = tmp_path / "o"
    assert main(["export", str(folder), "--target", "rpi-zero", "--format", "arduino",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--format arduino is for arduino-mega, mkr1000, stm32f4" in err
    assert not out.exists()


# -- processor in the loop ---------------------------------------------------------------------
@pytest.mark.parametrize("target", ["arduino-mega", "mkr1000", "stm32f4", "rpi-zero"])
def test_firmware_in_the_loop_is_the_reference_and_counts_its_cost(toolchain, target):
    """FirmwareTorque on every board: the int8 torque the firmware sends back is
    int8_torque bit for bit, and each call's count (exact cycles on the AVR, instructions on
    the ARM boards) is measure()'s for the same state, within the call's few instructions."""
    from penndyn.embedded import FirmwareTorque
    from penndyn.embedded._measure import bench_inputs

    model, calib = random_model(SMALL, seed=9)
    qm = quantize(model, *calib)
    sources = generate(model, True, calib)
    cost = measure(sources, get_target(target), reps=2)
    q, qd, qdd = states(3, count=4, seed=3)
    with FirmwareTorque(sources, target) as firmware:
        for i in range(len(q)):
            got = firmware(q[i], qd[i], qdd[i])
            want = int8_torque(qm, q[i:i + 1], qd[i:i + 1], qdd[i:i + 1])[0]
            np.testing.assert_array_equal(got.astype(np.float32), want)
        got = firmware(*bench_inputs(3))  # the state measure() times
    np.testing.assert_array_equal(got.astype(np.float32), np.float32(cost.result))
    counts = firmware.cycles if target == "arduino-mega" else firmware.instructions
    assert len(counts) == len(q) + 1
    assert abs(counts[-1] - (cost.cycles if target == "arduino-mega"
                             else cost.instructions)) <= 10, (counts[-1], cost)
    # other states take a few other branches
    assert all(abs(n - counts[-1]) <= 2e-2 * counts[-1] for n in counts)


@pytest.mark.slow  # about 9 s on 2 idle cores
def test_reproduce_fig1_pil_quick(toolchain, tmp_path, capsys):
    """The PIL loop closes: 200 Hz without a missed deadline, the firmware's tracking
    beside the Python model's; 1 kHz is reported against its 1 ms period."""
    out = tmp_path / "f1"
    assert main(["reproduce", "fig1-pil", "--quick", "--out", str(out)]) == 0
    payload = json.loads((out / "fig1-pil.json").read_text())
    slow, fast = payload["results"]["200"], payload["results"]["1000"]
    assert slow["steps"] == 200 and fast["steps"] == 1000
    assert slow["missed_deadlines"] == 0 and slow["period_ms"] == 5.0
    assert fast["missed_deadlines"] == int(np.sum(np.array(
        payload["per_step"]["1000"]["latency_ms"]) > 1.0))
    assert np.isfinite(slow["tracking_rms_rad"]["firmware"])
    assert (out / "fig1-pil.png").stat().st_size > 10_000


def test_control_on_a_board_refuses_what_it_cannot_do(tmp_path, capsys):
    model, _ = random_model(SMALL, seed=3)
    folder = save_model(model, tmp_path / "m")
    for extra, message in ((["--on", "esp32"], "runs on arduino-mega, mkr1000, stm32f4, "
                                               "rpi-zero, not 'esp32'"),
                           (["--on", "stm32f4", "--int8"], "--int8 needs --data"),
                           (["--int8"], "go with --on TARGET")):
        assert main(["control", str(folder), "--robot", "robot-friction", *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err


def test_control_on_a_board_too_slow_for_the_rate_is_refused(toolchain, tmp_path, capsys):
    """The float32 torque takes about 41 ms on the Arduino Mega: a 1 kHz loop is refused
    before it runs, with the latency and the period, and no --json is written."""
    model, _ = random_model(SMALL, seed=3)
    folder = save_model(model, tmp_path / "m")
    out = tmp_path / "pil.json"
    assert main(["control", str(folder), "--robot", "robot-friction", "--on", "arduino-mega",
                 "--rate", "1000", "--json", str(out)]) == 2
    err = capsys.readouterr().err
    assert "ms per torque" in err and "more than the 1 ms period at 1000 Hz" in err, err
    assert err.count("\n") == 1 and not out.exists()


@pytest.mark.parametrize("target,rate", [("arduino-mega", 50.0), ("rpi-zero", 1000.0)])
def test_control_on_a_board_writes_every_steps_cost(toolchain, tmp_path, capsys, target, rate):
    """`penndyn control --on`: the --json report has one cost per step (exact cycles on the
    AVR; instructions and estimated cycles on the ARM boards), the worst step and the
    missed deadlines, counted against the period."""
    model, calib = random_model(SMALL, seed=3)
    folder = save_model(model, tmp_path / "m")
    data = tmp_path / "d.npz"
    Dataset(t=np.arange(len(calib[0])) * 0.01, q=calib[0], qd=calib[1],
            qdd=np.zeros_like(calib[0]), tau_m=np.zeros_like(calib[0])).save(data)
    out = tmp_path / "pil.json"
    assert main(["control", str(folder), "--robot", "robot-friction", "--on", target,
                 "--int8", "--data", str(data), "--rate", f"{rate:g}", "--seconds", "0.2",
                 "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    steps = r["per_step"]
    assert r["steps"] == len(steps["cycles"]) == len(steps["latency_ms"]) == round(0.2 * rate)
    assert r["cycles"]["exact"] == (target == "arduino-mega")
    assert ("instructions" in steps) == (target != "arduino-mega")
    assert r["missed_deadlines"] == sum(x > 1e3 / rate for x in steps["latency_ms"])
    assert r["worst_step"]["latency_ms"] == max(steps["latency_ms"])
    assert "missed deadlines: " in capsys.readouterr().out



@pytest.mark.toolchain
def test_a_new_board_of_a_known_simulator_is_one_target(toolchain, monkeypatch):
    """A board given as data only (here the STM32F4 under another name) is measured and
    runs in the loop like the shipped one: nothing in measure or the PIL branches on
    the board's name."""
    from dataclasses import replace

    from penndyn.embedded import FirmwareTorque, _targets

    board = replace(get_target("stm32f4"), name="my-m4")
    monkeypatch.setitem(_targets.TARGETS, "my-m4", board)
    model, calib = random_model(SMALL)
    sources = generate(model, True, calib)
    ours, shipped = measure(sources, board, reps=2), measure(sources, get_target("stm32f4"),
                                                             reps=2)
    assert ours.target == "my-m4" and ours.cycles == shipped.cycles
    q, qd, qdd = (np.full(3, v, np.float32) for v in (0.1, -0.2, 0.3))
    with FirmwareTorque(sources, "stm32f4") as firmware:
        expected = firmware(q, qd, qdd)
    with FirmwareTorque(sources, "my-m4") as firmware:
        np.testing.assert_array_equal(firmware(q, qd, qdd), expected)
        assert len(firmware.instructions) == 1 and firmware.instructions[0] > 0


def test_nothing_in_embedded_branches_on_a_board_or_simulator_name():
    from pathlib import Path

    import penndyn.embedded as embedded

    package = Path(embedded.__file__).parent
    names = ('"arduino-mega"', '"mkr1000"', '"stm32f4"', '"rpi-zero"', '"simavr"',
             '"qemu-system"', '"qemu-user"')
    offenders = []
    for path in sorted(package.glob("*.py")):
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            code = line.split("#")[0]
            if any(f"== {n}" in code or f"!= {n}" in code or f"{n}:" in code
                   for n in names) and path.name not in ("_targets.py", "_simulators.py"):
                offenders.append(f"{path.name}:{number}: {line.strip()}")
    assert offenders == []
