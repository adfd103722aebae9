"""Hybrids fitted and kept: `penndyn hybrid` and `train.fit_hybrid` / `save_hybrid`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from penndyn import sim, train
from penndyn.cli import main
from penndyn.data import Dataset
from penndyn.errors import DataError, PenndynError
from penndyn.metrics import nmse_per_joint
from penndyn.models import ModelConfig

BUDGET = train.HybridBudget((16,), steps=30, gp_inducing=32, gp_iterations=20, threads=1)
#: How the fixture's model was validated (``TrainConfig``'s default).
VALIDATION = train.TrainConfig().validation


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


@pytest.mark.parametrize("residual", train.HYBRID_KINDS)
def test_every_hybrid_is_kept_and_loads_to_the_same_torque(trained, tmp_path, residual):
    root, model, (train_set, val_set, _), held = trained
    hybrid = train.fit_hybrid(model, train_set, val_set, residual, BUDGET,
                              validation=VALIDATION)
    assert train.hybrid_name(hybrid) == residual
    if "+" in residual:  # the correction of the model plus its MLP residual
        assert train.hybrid_name(hybrid.base) == "mlp"
    if residual == "per-joint":  # per joint the model or a hybrid, the best on validation
        for j, name in enumerate(hybrid.names):
            alone = train.fit_hybrid(model, train_set, val_set, name, BUDGET,
                                     validation=VALIDATION) if name != "penn" else model
            assert train.hybrid_name(alone) == name
            own = getattr(alone, "validation_nmse_per_joint", None)
            if own is None:
                pred = train.base_latents(alone, val_set.q, val_set.qd, val_set.qdd)["total"]
                own = nmse_per_joint(pred, val_set.tau_m)
            assert own[j] == pytest.approx(hybrid.validation_nmse_per_joint[j], rel=1e-9)
    if residual == "stack":  # per joint a convex mix, no worse on validation than a part
        w = np.array(hybrid.weights)
        assert w.shape == (3, len(train.HYBRIDS) + 1 + 2)
        assert np.all(w >= 0) and np.allclose(w.sum(axis=1), 1.0)
        # held-out trajectories: extrapolation, so the black boxes but k-NN
        assert hybrid.names[-2:] == ["black-box-mlp", "black-box-gp"]
        for j in range(3):
            for i in np.flatnonzero(w[j] > 0):
                own = hybrid.models[i]
                pred = getattr(own, "validation_prediction", None)
                if pred is None:
                    pred = train.base_latents(own, val_set.q, val_set.qd, val_set.qdd)["total"]
                part = nmse_per_joint(pred, val_set.tau_m)[j]
                assert hybrid.validation_nmse_per_joint[j] <= part * 1.001 + 1e-12
    out = train.save_hybrid(hybrid, tmp_path / "h", root / "m")
    assert train.is_hybrid(out) and not train.is_baseline(out)
    again = train.load_hybrid(out)
    assert train.hybrid_name(again) == residual
    before = train.base_latents(hybrid, held.q, held.qd, held.qdd)["total"]
    after = train.base_latents(again, held.q, held.qd, held.qdd)["total"]
    np.testing.assert_allclose(after, before, rtol=1e-6, atol=1e-9)
    alone = train.base_latents(model, held.q, held.qd, held.qdd)["total"]
    assert not np.allclose(before, alone)  # it corrects the model, on every kind tried here


class _Shifted:
    """The true torque plus ``error(q)``: a candidate whose error a stack can cancel."""

    def __init__(self, error):
        self.error = error

    def latents(self, q, qd, qdd):
        return {"total": self.truth(q, qd, qdd) + self.error(q)}


def test_the_stack_cancels_errors_and_scores_out_of_sample(trained, friction_robot):
    """Two candidates whose errors are opposite (+e and -e, e a function of q) stack to the
    truth with weights 1/2 each, and a third, worse one gets none. A k-NN candidate is
    weighed by its prediction of the validation rows from before they joined its
    neighbours (which it would fit exactly): the score it was chosen by."""
    _, _, (train_set, val_set, _), held = trained
    base = train.fit_least_squares(friction_robot, train_set)  # exact on this clean log

    def truth(q, qd, qdd):
        return train.base_latents(base, q, qd, qdd)["total"]

    def e(q):
        return 0.3 * np.sin(3.0 * q) + 0.2

    plus, minus = _Shifted(e), _Shifted(lambda q: -e(q))
    far = _Shifted(lambda q: 1.0 + 0.5 * np.cos(5.0 * q))  # not in the others' span
    for c in (plus, minus, far):
        c.truth = truth
    stack = train.fit_stack({"plus": plus, "minus": minus, "far": far}, val_set)
    np.testing.assert_allclose(stack.weights, [[0.5, 0.5, 0.0]] * 3, atol=1e-6)
    assert stack.models[2] is None  # weighed by no joint: not kept
    pred = train.base_latents(stack, held.q, held.qd, held.qdd)["total"]
    np.testing.assert_allclose(pred, truth(held.q, held.qd, held.qdd), atol=1e-5)
    knn = train.fit_knn(train_set, val_set)
    inside = train.base_latents(knn, val_set.q, val_set.qd, val_set.qdd)["total"]
    assert np.allclose(inside, val_set.tau_m)  # its own validation rows: fitted exactly
    np.testing.assert_allclose(nmse_per_joint(knn.validation_prediction, val_set.tau_m),
                               knn.validation_nmse_per_joint, rtol=1e-9)
    stack = train.fit_stack({"plus": plus, "knn": knn}, val_set)
    mixed = np.einsum("rjc,jc->rj", np.stack([truth(val_set.q, val_set.qd, val_set.qdd)
                                              + e(val_set.q), knn.validation_prediction], 2),
                      np.array(stack.weights))
    np.testing.assert_allclose(stack.validation_nmse_per_joint,
                               nmse_per_joint(mixed, val_set.tau_m), rtol=1e-6)
    assert max(stack.validation_nmse_per_joint) > 1e-6  # not the in-sample exact fit


def test_the_stack_keeps_only_the_best_of_a_group(trained, friction_robot):
    """``best_of``: of a group of close candidates (a model and its hybrids) only the one
    of lowest mean validation nMSE is stacked. Here ``plus`` and ``minus`` would cancel
    to the truth together, but as one group only the smaller error (``minus``, -0.5 e
    against +e) is kept, mixed with the candidate outside the group; an unknown name is
    an error."""
    _, _, (train_set, val_set, _), _ = trained
    base = train.fit_least_squares(friction_robot, train_set)

    def truth(q, qd, qdd):
        return train.base_latents(base, q, qd, qdd)["total"]

    def e(q):
        return 0.3 * np.sin(3.0 * q) + 0.2

    plus, minus = _Shifted(e), _Shifted(lambda q: -0.5 * e(q))
    other = _Shifted(lambda q: 0.5 * e(q))
    for c in (plus, minus, other):
        c.truth = truth
    stack = train.fit_stack({"plus": plus, "minus": minus, "other": other}, val_set,
                            best_of=["plus", "minus"])
    w = np.array(stack.weights)
    assert np.all(w[:, 0] == 0.0) and stack.models[0] is None
    np.testing.assert_allclose(w[:, 1:], [[0.5, 0.5]] * 3, atol=1e-6)  # -e/4 + e/4 = 0
    with pytest.raises(DataError, match="not candidates"):
        train.fit_stack({"plus": plus}, val_set, best_of=["penn"])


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
    hybrid = train.fit_hybrid(base, shifted(train_set), shifted(val_set), residual, budget,
                              validation=VALIDATION)
    target = shifted(held)
    for model, expected in ((base, [0.0, 2.0, 0.0]), (hybrid, [0.0, 0.0, 0.0])):
        pred = train.base_latents(model, target.q, target.qd, target.qdd)["total"]
        np.testing.assert_allclose((target.tau_m - pred).mean(axis=0), expected, atol=0.1)


def test_the_stack_mixes_in_k_nn_only_where_the_validation_is_by_rows(trained):
    """Validation by rows (interpolation): the stack may weigh the black-box k-NN; by
    segments or trajectories (extrapolation) it is not a candidate. An unknown split is a
    one-line error."""
    assert train.stacked_black_boxes("rows") == train.BLACK_BOXES
    for held_out in ("segments", "trajectories"):
        kept = train.stacked_black_boxes(held_out)
        assert "black-box-knn" not in kept and set(kept) == \
            set(train.BLACK_BOXES) - set(train.LEFT_OUT_WHEN_EXTRAPOLATING)
    with pytest.raises(PenndynError, match="validation must be one of"):
        train.stacked_black_boxes("time")
    _, model, (train_set, val_set, _), _ = trained
    stack = train.fit_hybrid(model, train_set, val_set, "stack", BUDGET, validation="rows")
    assert stack.names[-3:] == list(train.BLACK_BOXES)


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


def test_cli_hybrid_stack_reports_its_weights_and_evaluates_the_same(capsys, trained,
                                                                     tmp_path):
    root, _, _, held = trained
    out = tmp_path / "s"
    assert main(["hybrid", str(root / "m"), str(root / "d.npz"), "--residual", "stack",
                 "--steps", "30", "--hidden", "16", "--inducing", "16", "--gp-iterations",
                 "5", "--threads", "1", "--test", str(root / "held.npz"), "--save", str(out),
                 "--json", str(tmp_path / "s.json")]) == 0
    text = capsys.readouterr().out
    assert "weight of the model and its hybrids per joint" in text
    assert "black boxes stacked: black-box-mlp, black-box-gp (validation by trajectories" \
        in text
    info = json.loads((tmp_path / "s.json").read_text())
    assert info["stacked_black_boxes"] == ["black-box-mlp", "black-box-gp"]
    assert not set(info["stack_weights"]) & set(train.LEFT_OUT_WHEN_EXTRAPOLATING)
    weights = np.array(list(info["stack_weights"].values()))  # (parts kept, joints)
    np.testing.assert_allclose(weights.sum(axis=0), 1.0, atol=1e-9)
    physics = sum(np.array(w) for n, w in info["stack_weights"].items()
                  if n not in train.BLACK_BOXES)
    np.testing.assert_allclose(info["physics_share_per_joint"],
                               physics if np.ndim(physics) else [0.0] * 3, atol=1e-9)
    kept = {p.name for p in out.iterdir() if p.name.startswith("candidate-")}
    assert kept == {f"candidate-{n}" for n in info["stack_weights"]}
    assert main(["evaluate", str(out), str(root / "held.npz"), "--json",
                 str(tmp_path / "e.json")]) == 0
    capsys.readouterr()
    again = json.loads((tmp_path / "e.json").read_text())
    np.testing.assert_allclose(again["nmse_per_joint"], info["hybrid"]["nmse_per_joint"],
                               rtol=1e-6)
