"""Hybrids fitted and kept: `penndyn hybrid` and `train.fit_hybrid` / `save_hybrid`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from penndyn import sim, train
from penndyn.cli import main
from penndyn.data import Dataset
from penndyn.metrics import nmse_per_joint
from penndyn.models import ModelConfig

BUDGET = train.HybridBudget((16,), steps=30, gp_inducing=32, gp_iterations=20, threads=1)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, friction_robot):
    """A briefly trained PENN (its folder), the data set it was trained on, a held-out
    data set and the model's split."""
    root = tmp_path_factory.mktemp("hybrid")
    data = sim.simulate(friction_robot, sim.random_trajectories(friction_robot, 4, 4.0,
                                                                "mixed", seed=5),
                        4.0, rate=50.0, seed=5)
    held = sim.simulate(friction_robot, sim.random_trajectories(friction_robot, 1, 4.0,
                                                                "mixed", seed=6),
                        4.0, rate=50.0, seed=6)
    data.save(root / "d.npz")
    held.save(root / "held.npz")
    config = train.TrainConfig(steps=40, threads=1)
    train.train(data, ModelConfig("penn", 3), config, out=root / "m")
    parts = train.split_for_training(data, config)
    return root, train.load_model(root / "m"), parts, held


@pytest.mark.parametrize("residual", [*train.HYBRIDS, "per-joint"])
def test_every_hybrid_is_kept_and_loads_to_the_same_torque(trained, tmp_path, residual):
    root, model, (train_set, val_set, _), held = trained
    hybrid = train.fit_hybrid(model, train_set, val_set, residual, BUDGET)
    assert train.hybrid_name(hybrid) == residual
    if "+" in residual:  # the correction of the model plus its MLP residual
        assert train.hybrid_name(hybrid.base) == "mlp"
    if residual == "per-joint":  # per joint the model or a hybrid, the best on validation
        for j, name in enumerate(hybrid.names):
            alone = train.fit_hybrid(model, train_set, val_set, name, BUDGET) \
                if name != "penn" else model
            assert train.hybrid_name(alone) == name
            own = getattr(alone, "validation_nmse_per_joint", None)
            if own is None:
                pred = train.base_latents(alone, val_set.q, val_set.qd, val_set.qdd)["total"]
                own = nmse_per_joint(pred, val_set.tau_m)
            assert own[j] == pytest.approx(hybrid.validation_nmse_per_joint[j], rel=1e-9)
    out = train.save_hybrid(hybrid, tmp_path / "h", root / "m")
    assert train.is_hybrid(out) and not train.is_baseline(out)
    again = train.load_hybrid(out)
    assert train.hybrid_name(again) == residual
    before = train.base_latents(hybrid, held.q, held.qd, held.qdd)["total"]
    after = train.base_latents(again, held.q, held.qd, held.qdd)["total"]
    np.testing.assert_allclose(after, before, rtol=1e-6, atol=1e-9)
    alone = train.base_latents(model, held.q, held.qd, held.qdd)["total"]
    assert not np.allclose(before, alone)  # it corrects the model, on every kind tried here


@pytest.mark.parametrize("residual", ["mlp", "knn", "gp"])
def test_the_hybrid_learns_what_the_model_misses(trained, friction_robot, residual):
    """A torque the physics does not hold (an offset of 2 N m on one joint, as a torque
    sensor's) is what the correction learns. The base is least squares from the robot's
    kinematics, exact on this noise-free log, so its residual is the offset alone: the
    hybrid's mean error on held-out motion is near zero on every joint where the base's
    is the offset."""
    _, _, (train_set, val_set, _), held = trained

    def shifted(d: Dataset) -> Dataset:
        tau = d.tau_m.copy()
        tau[:, 1] += 2.0  # N m
        return Dataset(t=d.t, q=d.q, qd=d.qd, qdd=d.qdd, tau_m=tau, trajectory=d.trajectory)

    base = train.fit_least_squares(friction_robot, train_set)
    budget = train.HybridBudget((32, 32), steps=300, gp_inducing=32, gp_iterations=20,
                                threads=1)
    hybrid = train.fit_hybrid(base, shifted(train_set), shifted(val_set), residual, budget)
    target = shifted(held)
    for model, expected in ((base, [0.0, 2.0, 0.0]), (hybrid, [0.0, 0.0, 0.0])):
        pred = train.base_latents(model, target.q, target.qd, target.qdd)["total"]
        np.testing.assert_allclose((target.tau_m - pred).mean(axis=0), expected, atol=0.1)


def test_cli_hybrid_saves_evaluates_and_refuses(capsys, trained, tmp_path):
    root, _, _, held = trained
    out = tmp_path / "h"
    argv = ["hybrid", str(root / "m"), str(root / "d.npz"), "--residual", "mlp+knn",
            "--steps", "30", "--hidden", "16", "--threads", "1", "--test",
            str(root / "held.npz"), "--save", str(out), "--json", str(tmp_path / "h.json")]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "the model alone" in text and "nMSE per joint" in text and "saved to" in text
    info = json.loads((tmp_path / "h.json").read_text())
    assert info["test_samples"] == len(held) and len(info["hybrid"]["nmse_per_joint"]) == 3
    # scored on the given file, so all of the model's data set fits the correction
    assert info["train_samples"] + info["validation_samples"] == len(Dataset.load(
        root / "d.npz"))
    assert main(["evaluate", str(out), str(root / "held.npz"), "--json",
                 str(tmp_path / "e.json")]) == 0
    assert "(a hybrid)" in capsys.readouterr().out
    again = json.loads((tmp_path / "e.json").read_text())
    np.testing.assert_allclose(again["nmse_per_joint"], info["hybrid"]["nmse_per_joint"],
                               rtol=1e-6)
    # there already: replaced only with --force
    assert main(argv) == 2
    assert "--force" in capsys.readouterr().err
    assert main([*argv, "--force"]) == 0
    capsys.readouterr()
    # a folder penndyn did not write is refused before any work, and left as it was
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    assert main([*argv, "--save", str(mine)]) == 2
    assert "did not write" in capsys.readouterr().err
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]
    # another data set than the model's: one line, nothing written
    assert main(["hybrid", str(root / "m"), str(root / "held.npz"), "--residual", "knn",
                 "--save", str(tmp_path / "other")]) == 2
    err = capsys.readouterr().err
    assert "give the data set it was trained on" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "other").exists()
    # a hybrid or a baseline is not a model to correct
    assert main(["hybrid", str(out), str(root / "d.npz"), "--residual", "knn"]) == 2
    assert "not a model folder of penndyn train" in capsys.readouterr().err
    # a changed file of the hybrid is refused on load
    weights = out / "base" / "residual" / "arrays.safetensors"
    weights.write_bytes(weights.read_bytes()[:-8] + b"00000000")
    assert main(["evaluate", str(out), str(root / "held.npz")]) == 2
    err = capsys.readouterr().err
    assert "not the file penndyn wrote" in err and "Traceback" not in err
