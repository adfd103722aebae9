"""Training: model folder, repeatability, resume after a kill, divergence, bad input."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from penndyn import robots, sim, train
from penndyn.errors import DataError, PenndynError
from penndyn.models import ModelConfig, ModelConfigError, predict
from penndyn.train import _loop, _split, _state

SMALL = dict(hidden=(16, 16))
FAST = train.TrainConfig(epochs=6, static_epochs=4, refine_epochs=0, batch_size=256,
                         checkpoint_every=2)


@pytest.fixture(scope="module")
def small_data(friction_robot):
    refs = sim.random_trajectories(friction_robot, 6, 6.0, "mixed", seed=11)
    return sim.simulate(friction_robot, refs, 6.0, rate=50.0)


def weights(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def test_train_writes_the_model_folder_and_reloads(small_data, tmp_path):
    out = tmp_path / "m"
    result = train.train(small_data, ModelConfig("tspenn", 3, **SMALL), FAST, out=out,
                         alpha="per-joint")
    names = sorted(p.name for p in out.iterdir())
    assert names == ["config.json", "metrics.json", "penndyn.json", "train_log.jsonl",
                     "weights.safetensors"]
    metrics = json.loads((out / "metrics.json").read_text())
    train_split = train.split_for_training(small_data, FAST)[0]
    scaling = train.choose_joint_scaling(train_split)
    assert metrics["alpha"] == scaling.alpha
    assert metrics["joint_scale"] == list(scaling.joint_scale)
    assert metrics["alpha_source"].startswith("per joint")
    assert len(metrics["test_error_percent_per_joint"]) == 3
    assert metrics["test_worst_joint"] == int(np.argmax(metrics["test_error_percent_per_joint"]))
    assert metrics["epochs_run"] == {"gravity": 4, "dynamics": 6}
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["phase"] for r in log] == ["gravity"] * 4 + ["dynamics"] * 6
    loaded = train.load_model(out)
    x = (small_data.q[:20], small_data.qd[:20], small_data.qdd[:20])
    assert np.array_equal(predict(loaded, *x)["total"], predict(result.model, *x)["total"])
    assert json.loads((out / "config.json").read_text())["model"]["alpha"] == metrics["alpha"]
    assert loaded.config == result.model.config  # the scaling and normalization round-trip


def test_joint_scaling_gives_every_joint_the_same_virtual_torque(small_data):
    split = train.split_for_training(small_data, FAST)[0]
    s = train.choose_joint_scaling(split, exponent=1.0)
    rms = np.sqrt(np.mean(split.tau_m**2, axis=0))
    virtual = s.alpha * np.array(s.joint_scale) * rms
    # every joint's virtual torque has the target RMS (up to the 3-4 digit rounding)
    assert np.allclose(virtual, train.ALPHA_TARGET_RMS, rtol=5e-3)
    assert np.exp(np.mean(np.log(s.joint_scale))) == pytest.approx(1.0, rel=5e-3)
    # the default evens out half of the spread on a log scale; 0 is the scalar alpha
    half = train.choose_joint_scaling(split)
    assert np.allclose(half.joint_scale, np.sqrt(s.joint_scale), rtol=5e-3)
    assert half.alpha == s.alpha
    assert train.choose_joint_scaling(split, exponent=0.0).joint_scale == (1.0,) * 3
    with pytest.raises(PenndynError, match="exponent"):
        train.choose_joint_scaling(split, exponent=2.0)
    assert np.allclose(s.q_mean, split.q.mean(axis=0), rtol=1e-5, atol=1e-9)
    assert np.allclose(s.qd_std, np.sqrt(np.mean(split.qd**2, axis=0)), rtol=1e-3)
    # equal torques on every joint: k = 1, alpha is the paper's scalar alpha
    flat = dataclasses.replace(split, tau_m=np.full_like(split.tau_m, 2.0))
    same = train.choose_joint_scaling(flat)
    assert same.joint_scale == (1.0,) * 3 and same.alpha == 5.0


def test_a_joint_without_torque_cannot_be_scaled(small_data):
    tau = small_data.tau_m.copy()
    tau[:, 1] = 0.0
    dead = dataclasses.replace(small_data, tau_m=tau)
    with pytest.raises(DataError, match=r"joint\(s\) 1 is all zero.*--alpha scalar"):
        train.choose_joint_scaling(dead)
    # the scalar alpha still trains it
    result = train.train(dead, ModelConfig("penn", 3, **SMALL), FAST)
    assert result.model.config.joint_scale is None


def test_default_alpha_is_the_paper_scalar(small_data):
    result = train.train(small_data, ModelConfig("penn", 3, **SMALL), FAST)
    split = train.split_for_training(small_data, FAST)[0]
    assert result.metrics["alpha"] == train.choose_alpha(split.tau_m)
    c = result.model.config
    assert (c.joint_scale, c.q_mean, c.qd_std, c.mass_input_std) == (None, None, None, None)
    with pytest.raises(PenndynError, match="alpha takes"):
        train.train(small_data, ModelConfig("penn", 3, **SMALL), FAST, alpha="per joint")


def test_two_step_training_freezes_gravity(small_data):
    cfg = ModelConfig("tspenn", 3, **SMALL)
    only_static = train.train(small_data, cfg, train.TrainConfig(
        epochs=1, static_epochs=4, refine_epochs=0, batch_size=256))
    both = train.train(small_data, cfg, train.TrainConfig(
        epochs=6, static_epochs=4, refine_epochs=0, batch_size=256))
    for (name, a), b in zip(only_static.model.gravity_net.state_dict().items(),
                            both.model.gravity_net.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_seeded_training_repeats(small_data):
    cfg = ModelConfig("penn", 3, **SMALL)
    a = train.train(small_data, cfg, FAST)
    b = train.train(small_data, cfg, FAST)
    assert all(torch.equal(x, y) for x, y in zip(weights(a.model).values(),
                                                  weights(b.model).values(), strict=True))


def test_resume_after_a_kill_gives_the_same_model(small_data, tmp_path, monkeypatch):
    cfg = ModelConfig("tspenn", 3, **SMALL)
    whole = train.train(small_data, cfg, FAST, out=tmp_path / "whole")
    real_append = _state.append_log

    def killed(out_dir, record):
        real_append(out_dir, record)
        if record["phase"] == "dynamics" and record["epoch"] == 2:
            raise KeyboardInterrupt  # after the checkpoint at epoch 2, mid-phase

    monkeypatch.setattr(_state, "append_log", killed)
    with pytest.raises(KeyboardInterrupt):
        train.train(small_data, cfg, FAST, out=tmp_path / "cut")
    monkeypatch.setattr(_state, "append_log", real_append)
    with pytest.raises(PenndynError, match="unfinished run"):
        train.train(small_data, cfg, FAST, out=tmp_path / "cut")
    resumed = train.train(small_data, cfg, FAST, out=tmp_path / "cut", resume=True)
    assert resumed.metrics["resumed"]
    for x, y in zip(weights(whole.model).values(), weights(resumed.model).values(), strict=True):
        assert torch.equal(x, y)
    log = (tmp_path / "cut" / "train_log.jsonl").read_text().splitlines()
    assert len(log) == 10  # no epoch logged twice


def test_divergence_stops_with_a_clear_message(small_data, tmp_path, monkeypatch):
    real = _loop.loss_fn
    calls = {"n": 0}

    def poisoned(model, target, compiled, weights=None):
        fn = real(model, target, compiled, weights)

        def loss(*a):
            calls["n"] += 1
            value = fn(*a)
            return value * float("nan") if calls["n"] > 12 else value
        return loss

    monkeypatch.setattr(_loop, "loss_fn", poisoned)
    with pytest.raises(train.TrainingDiverged, match="diverged.*kept the last good weights"):
        train.train(small_data, ModelConfig("penn", 3, **SMALL), FAST, out=tmp_path / "d")
    kept = train.load_model(tmp_path / "d")
    assert all(torch.all(torch.isfinite(p)) for p in kept.parameters())


def test_bad_input(small_data, tmp_path):
    with pytest.raises(DataError, match="has 3 joints but the model is configured for 5"):
        train.train(small_data, ModelConfig("lnn", 5), FAST)
    moving = small_data.select(~small_data.static_mask())
    with pytest.raises(DataError, match=r"found 0.*Loosen"):
        train.train(moving, ModelConfig("tspenn", 3, **SMALL), FAST)
    out = tmp_path / "m"
    train.train(small_data, ModelConfig("lnn", 3, **SMALL), train.TrainConfig(epochs=1), out=out)
    (out / "weights.safetensors").write_bytes(b"garbage")
    with pytest.raises(ModelConfigError, match="corrupt"):
        train.load_model(out)
    config = json.loads((out / "config.json").read_text())
    config["model"]["hidden"] = [8, 8]
    (out / "config.json").write_text(json.dumps(config))
    train.train(small_data, ModelConfig("lnn", 3, **SMALL), train.TrainConfig(epochs=1),
                out=tmp_path / "m2")
    (tmp_path / "m2" / "config.json").write_text(json.dumps(config))
    with pytest.raises(ModelConfigError, match="has shape"):
        train.load_model(tmp_path / "m2")
    with pytest.raises(ModelConfigError, match="not found"):
        train.load_model(tmp_path / "nothing")


def test_refinement_trains_all_networks_after_the_two_steps(small_data, tmp_path):
    cfg = ModelConfig("tspenn", 3, **SMALL)
    two = train.train(small_data, cfg, FAST)
    three = train.train(small_data, cfg, train.TrainConfig(
        epochs=6, static_epochs=4, batch_size=256, refine_epochs=3), out=tmp_path / "r")
    assert three.metrics["epochs_run"] == {"gravity": 4, "dynamics": 6, "refine": 3}
    assert [r["phase"] for r in three.log][-3:] == ["refine"] * 3
    changed = [not torch.equal(a, b) for a, b in zip(
        two.model.gravity_net.state_dict().values(),
        three.model.gravity_net.state_dict().values(), strict=True)]
    assert any(changed)  # g is no longer frozen in the third step


def test_split_seed_draws_the_split_apart_from_the_weights_seed():
    data = sim.simulate(robots.load("robot-b"), sim.random_trajectories(
        robots.load("robot-b"), 6, 1.0, "mixed", 0), 1.0, 50.0, seed=0)
    by_split_seed = train.split_for_training(data, train.TrainConfig(seed=1, split_seed=2))
    by_seed = train.split_for_training(data, train.TrainConfig(seed=2))
    other = train.split_for_training(data, train.TrainConfig(seed=1))
    ids = [[sorted(set(part.trajectory_ids.tolist())) for part in parts]
           for parts in (by_split_seed, by_seed, other)]
    assert ids[0] == ids[1] and ids[0] != ids[2]


def test_arms_benchmark_quick_reports_every_joint(tmp_path):
    out = tmp_path / "arms.json"
    script = Path(__file__).parents[1] / "benchmarks" / "bench_arms.py"
    subprocess.run([sys.executable, str(script), "--quick", "--arms", "robot-5dof",
                    "--threads", "1", "--json", str(out)], check=True, capture_output=True)
    rows = json.loads(out.read_text())["rows"]
    assert [r["alpha"] for r in rows] == ["scalar", "per-joint"]
    for r in rows:
        assert len(r["error_percent_per_joint"]) == 5
        assert r["worst_joint"] == int(np.argmax(r["error_percent_per_joint"]))
        assert r["meets_bar"] == (r["error_percent"] <= 1 and
                                  max(r["error_percent_per_joint"]) <= 3)
    assert rows[0]["joint_scale"] is None and len(rows[1]["joint_scale"]) == 5


def test_auto_scales_per_joint_only_when_the_joints_torques_differ_25_fold(small_data):
    one = dataclasses.replace(FAST, epochs=1)
    spread = train.torque_spread(small_data.tau_m)
    assert spread < train.AUTO_SPREAD
    alike = train.train(small_data, ModelConfig("penn", 3, **SMALL), one).metrics
    assert alike["joint_scale"] is None and "scalar" in alike["alpha_source"]
    tau = small_data.tau_m.copy()
    tau[:, 2] *= 1e-3  # a joint whose torques are 1000x smaller
    apart = dataclasses.replace(small_data, tau_m=tau)
    assert train.torque_spread(apart.tau_m) >= train.AUTO_SPREAD
    m = train.train(apart, ModelConfig("penn", 3, **SMALL), one).metrics
    part = train.split_for_training(apart, one)[0]  # the scale comes from the training split
    rms = np.sqrt(np.mean(part.tau_m ** 2, axis=0))
    k = np.array(m["joint_scale"])  # exponent 1: alpha k_j RMS(tau_j) equal on every joint
    np.testing.assert_allclose(k * rms / np.mean(k * rms), 1.0, rtol=2e-3)
    assert m["alpha_source"].startswith("auto (joint torque spread")


def test_auto_scales_tspenn_per_joint_from_a_10_fold_spread(small_data):
    one = dataclasses.replace(FAST, epochs=1, static_epochs=1)
    rms = np.sqrt(np.mean(small_data.tau_m ** 2, axis=0))
    assert train.torque_spread(small_data.tau_m) < 15
    tau = small_data.tau_m.copy()
    tau[:, 2] *= rms.max() / 15 / rms[2]  # joint 2's RMS torque 15x below the largest
    apart = dataclasses.replace(small_data, tau_m=tau)
    part = train.split_for_training(apart, one)[0]
    assert train.AUTO_SPREAD_TSPENN <= train.torque_spread(part.tau_m) < train.AUTO_SPREAD
    ts = train.train(apart, ModelConfig("tspenn", 3, **SMALL), one).metrics
    penn = train.train(apart, ModelConfig("penn", 3, **SMALL), one).metrics
    assert ts["joint_scale"] is not None and "per joint" in ts["alpha_source"]
    assert penn["joint_scale"] is None and "scalar" in penn["alpha_source"]
    assert train.auto_spread("tspenn") == train.AUTO_SPREAD_TSPENN
    assert train.auto_spread("penn") == train.auto_spread("lnn") == train.AUTO_SPREAD


def test_the_arms_journal_refits_only_the_rows_a_changed_rule_touches():
    from penndyn.reproduce.arms import _row_settings

    old = {"seed": 0, "auto_scaling": {"spread": 100.0, "exponent": 1.0}}
    new = {"seed": 0, "auto_scaling": {"spread": 100.0, "spread_tspenn": 10.0,
                                       "exponent": 1.0}}
    assert _row_settings(old, "penn") == _row_settings(new, "penn")
    assert _row_settings(old, "tspenn") != _row_settings(new, "tspenn")
    assert _row_settings({**new, "seed": 1}, "penn") != _row_settings(new, "penn")


def test_a_checkpoint_from_before_the_physical_gain_resumes_at_gain_one():
    recorded = dataclasses.asdict(train.TrainConfig())
    assert train.TrainConfig.from_dict(recorded).physical_lr_gain == 10.0
    recorded.pop("physical_lr_gain")
    assert train.TrainConfig.from_dict(recorded).physical_lr_gain == 1.0


def test_too_little_or_degenerate_data_is_warned_of_before_training(small_data, tmp_path,
                                                                    capsys):
    """A 3-row CSV trained with exit 0 and no word (validation error 98.6 %); now one
    warning line each for far too few equations and a joint that does not move, and
    none on the tests' ordinary data."""
    from penndyn.cli import main

    csv = tmp_path / "tiny.csv"
    csv.write_text("q1,qd1,qdd1,tau1\n" + "".join(f"{0.1 * i},0.2,0,{1 + i}\n"
                                                  for i in range(3)))
    assert main(["data", "import", str(csv), "--robot-dof", "1", "--rate", "100",
                 "--out", str(tmp_path / "tiny.npz")]) == 0
    capsys.readouterr()
    assert main(["train", str(tmp_path / "tiny.npz"), "--model", "penn", "--hidden", "8",
                 "--epochs", "1", "--out", str(tmp_path / "m")]) == 0
    warned = [line for line in capsys.readouterr().err.splitlines()
              if line.startswith("penndyn: warning: ")]
    assert any("1 torque equations for a model of" in w and "far too few" in w
               for w in warned), warned
    assert any("joint(s) 1 do not move" in w for w in warned), warned

    q = small_data.q.copy()
    q[:, 1] = 0.3
    still = dataclasses.replace(small_data, q=q)
    lines = _split.data_warnings(still, 100)
    assert lines == ["joint(s) 2 do not move in the training split (range < 0.001 rad): "
                     "their inertia and friction are not learnt"]
    pose = dataclasses.replace(small_data, q=np.tile(small_data.q[:1], (len(small_data), 1)))
    assert "at one pose" in _split.data_warnings(pose, 100)[0]
    assert _split.data_warnings(small_data, 100) == []


def test_library_seeding_leaves_the_callers_generator_alone(small_data):
    """Training, the baselines, a random model and the RL controller seed torch's global
    generator for their weights; the caller's generator comes back as it was."""
    from penndyn.embedded._api import random_model
    from penndyn.nas import SearchSpace, make_searcher

    a, b, _ = train.split_for_training(small_data, train.TrainConfig())
    calls = [
        lambda: train.train(small_data, ModelConfig("penn", 3, hidden=(8,)),
                            train.TrainConfig(epochs=1)),
        lambda: train.train_mlp(a, b, (8,), steps=5, seed=3),
        lambda: train.fit_sparse_gp(a, b, inducing=4, iterations=2, seed=2),
        lambda: random_model(ModelConfig("penn", 3, hidden=(8,)), seed=4),
        lambda: make_searcher("rl", SearchSpace(widths=(0, 8), max_layers=1,
                                                alphas=(1.0,)), 5),
    ]
    torch.manual_seed(999)
    want = torch.rand(3)
    for call in calls:
        torch.manual_seed(999)
        call()
        assert torch.equal(torch.rand(3), want), call


def test_the_model_configuration_a_caller_gets_is_the_clis():
    """``train.model_config_for`` owns the ``--mass-model auto`` rule and
    ``train.alpha_option`` the alpha rule, for Python callers and the CLI alike."""
    assert train.model_config_for("penn", 3).mass_model == "network"
    chain = train.model_config_for("tspenn", 3, robot="robot-friction")
    assert chain.mass_model == "chain" and chain.kinematics is not None
    assert train.model_config_for("penn", 3, hidden=(8,)).hidden == (8,)
    for kwargs, match in (({"robot": "robot-friction", "mass_model": "network"}, "does not use"),
                          ({"mass_model": "chain"}, "needs the arm"),
                          ({"chain": "a:b"}, "give it with --robot"),
                          ({"mass_model": "bogus"}, "mass_model takes")):
        with pytest.raises(PenndynError, match=match):
            train.model_config_for("penn", 3, **kwargs)
    assert [train.alpha_option(v) for v in ("auto", "scalar", "per-joint", None, "2.5", 3)] \
        == ["auto", "scalar", "per-joint", None, 2.5, 3.0]
    for bad, match in (("big", "alpha takes"), ("nan", "finite and > 0"), (0, "> 0"),
                       (True, "> 0"), ("-1", "> 0")):
        with pytest.raises(PenndynError, match=match):
            train.alpha_option(bad)


def test_variance_joint_weighting_makes_the_loss_the_joints_mean_nmse():
    """With the per-joint scale (exponent 1: every joint's virtual RMS alike) the
    ``variance`` weights make the torque loss 100 / mean(ratio) times the mean over the
    joints of their nMSE on the training rows (ratio: mean square over variance), so a
    joint whose torque is mostly a constant counts by its variation; without the per-joint
    scale, or with ``none``, the loss is unweighted."""
    from penndyn.metrics import nmse_per_joint
    from penndyn.models import build
    from penndyn.train import _phases
    from penndyn.train._scaling import scale_model

    robot = robots.load("robot-7dof")
    data = sim.simulate(robot, sim.random_trajectories(robot, 3, 4.0, "mixed", seed=5), 4.0,
                        rate=50.0, seed=5)
    mc, source = scale_model(ModelConfig("penn", 7), data, "auto")
    assert "per joint" in source and "^1" in source  # exponent 1: virtual RMS alike
    model = build(mc).double()
    weights = _phases.joint_weights(model, data, train.TrainConfig())
    tau = data.tau_m.astype(np.float64)
    ratio = np.mean(tau * tau, axis=0) / np.var(tau, axis=0)
    np.testing.assert_allclose(weights, ratio / ratio.mean(), rtol=1e-5)
    assert max(weights) / min(weights) > 2  # the arm's joints differ: a real test
    phase = _phases.Phase("joint", list(model.parameters()), data, None, 1)
    batches = _phases.PhaseTensors.of(model, phase)
    with torch.no_grad():
        loss = float(_phases.loss_fn(model, "torque", False, weights)(*batches.train))
        pred = model.torque(*(torch.tensor(a, dtype=torch.float64)
                              for a in (data.q, data.qd, data.qdd))).numpy()
    expected = 100.0 / ratio.mean() * float(np.mean(nmse_per_joint(pred, tau)))
    assert loss == pytest.approx(expected, rel=5e-3)  # alpha and k kept to 3-4 digits
    assert _phases.joint_weights(model, data, train.TrainConfig(joint_weighting="none")) \
        is None
    scalar, _ = scale_model(ModelConfig("penn", 7), data, "scalar")
    assert _phases.joint_weights(build(scalar), data, train.TrainConfig()) is None
    # auto: the chain is not weighted unless asked
    chain = train.chain_config(mc, robot)
    assert _phases.joint_weights(build(chain), data, train.TrainConfig()) is None
    assert _phases.joint_weights(build(chain), data,
                                 train.TrainConfig(joint_weighting="variance")) == weights
    with pytest.raises(PenndynError, match="joint_weighting must be one of auto, variance, none"):
        train.TrainConfig(joint_weighting="rms")
