"""Real-robot logs: nMSE, the training budget in steps, validation splits, the
non-parametric baselines and the residual model, and ``reproduce real`` on a small
folder written here (the tests do not read the shipped logs or ../shared)."""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import arm_urdf

from penndyn import robots, sim, train
from penndyn.cli import main
from penndyn.data import Dataset, read_csv, write_csv
from penndyn.errors import DataError, PenndynError
from penndyn.metrics import joint_scores, nmse_per_joint
from penndyn.models import ModelConfig


def _table(rows: int, dof: int, seed: int = 0, noise: float = 0.0,
           fn=lambda s: np.sin(s)) -> Dataset:
    """A log of ``rows`` samples whose torque is ``fn`` of q (plus noise)."""
    rng = np.random.default_rng(seed)
    t = np.arange(rows) / 50.0
    q = np.stack([np.sin(0.7 * (j + 1) * t + j) for j in range(dof)], axis=1)
    qd = np.gradient(q, t, axis=0)
    qdd = np.gradient(qd, t, axis=0)
    tau = fn(q) * (1 + np.arange(dof)) + noise * rng.normal(size=q.shape)
    return Dataset(t=t, q=q, qd=qd, qdd=qdd, tau_m=tau)


class _SineModel:
    """A model whose torque is gains * sin(q) (N m), for ``_table``'s logs."""

    def __init__(self, gains):
        self.gains = np.array(gains)

    def latents(self, q, qd, qdd):
        total = np.sin(q) * self.gains
        return {"total": total, "gravity": total, "friction": 0 * total}


# -- metric -----------------------------------------------------------------------------------
def test_nmse_is_mse_over_each_joints_variance():
    rng = np.random.default_rng(1)
    actual = rng.normal(size=(200, 3)) * [1.0, 10.0, 0.01]
    pred = actual + rng.normal(size=(200, 3)) * [0.1, 1.0, 0.001]
    expected = np.mean((pred - actual) ** 2, axis=0) / np.var(actual, axis=0)
    np.testing.assert_allclose(nmse_per_joint(pred, actual), expected, rtol=1e-12)
    scores = joint_scores(pred, actual)
    assert scores["nmse"] == pytest.approx(expected.mean())
    assert len(scores["error_percent_per_joint"]) == 3
    # predicting each joint's mean scores 1 on every joint
    np.testing.assert_allclose(nmse_per_joint(np.broadcast_to(actual.mean(0), actual.shape),
                                              actual), 1.0, rtol=1e-12)


def test_nmse_of_a_constant_joint():
    actual = np.ones((10, 2))
    actual[:, 1] = np.arange(10)
    exact = nmse_per_joint(actual.copy(), actual)
    assert exact[0] == 0.0 and exact[1] == 0.0
    off = actual.copy()
    off[:, 0] += 1
    assert math.isinf(nmse_per_joint(off, actual)[0])


# -- budget and splits ------------------------------------------------------------------------
def test_budget_in_steps_does_not_shrink_with_the_data():
    config = train.TrainConfig(epochs=300, steps=1000, batch_size=100, patience=60)
    assert train.budget_epochs(config, 300, 1000) == (100, 20)  # 10 batches an epoch
    assert train.budget_epochs(config, 300, 10000) == (10, 2)  # 100 batches an epoch
    assert train.budget_epochs(config, 150, 1000) == (50, 10)  # a phase of half the epochs
    assert train.budget_epochs(config, 0, 1000)[0] == 0
    plain = train.TrainConfig(epochs=300, patience=60)
    assert train.budget_epochs(plain, 300, 10000) == (300, 60)
    with pytest.raises(PenndynError, match="steps"):
        train.TrainConfig(steps=0)
    with pytest.raises(PenndynError, match="validation"):
        train.TrainConfig(validation="shuffle")


def test_training_counts_steps_and_reports_convergence():
    data = _table(400, 2)
    config = train.TrainConfig(steps=24, batch_size=64, validation="rows", threads=1,
                               patience=1000)
    m = train.train(data, ModelConfig("penn", 2, hidden=(16,)), config).metrics
    batches = math.ceil(m["samples"]["train"] / 64)
    assert m["optimizer_steps"] == batches * math.ceil(24 / batches)
    assert m["validation_split"] == "rows"
    assert isinstance(m["converged"], bool)
    assert len(m["train_nmse_per_joint"]) == 2 and m["train_error_percent"] > 0
    assert len(m["test_nmse_per_joint"]) == 2


def test_validation_by_rows_and_by_segments():
    data = _table(1000, 2)
    parts = train.split_for_training(data, train.TrainConfig(validation="rows"))
    rows = np.concatenate([p.t for p in parts])
    assert sorted(rows.tolist()) == sorted(data.t.tolist())  # a partition of the rows
    assert [len(p) for p in parts] == [700, 150, 150]
    assert all(np.all(np.diff(p.t) > 0) for p in parts)
    # rows are interleaved: test rows lie between training rows
    assert parts[0].t.min() < parts[2].t.min() < parts[2].t.max() < parts[0].t.max()
    pieces = train.split_for_training(data, train.TrainConfig(validation="segments"))
    assert sum(len(p) for p in pieces) == len(data)
    # by segment: each part is made of whole pieces of 1/20 of the duration (50 rows)
    for p in pieces:
        index = np.rint(p.t * 50).astype(int)
        assert set(np.unique(index // 50)) == {i // 50 for i in index}
        assert len(p) % 50 == 0


def test_mlp_budget_in_steps():
    data = _table(300, 2)
    tr, val, _ = train.split_for_training(data, train.TrainConfig(validation="rows"))
    with pytest.raises(DataError, match="steps"):
        train.train_mlp(tr, val, (8,), steps=0)
    model = train.train_mlp(tr, val, (8,), steps=5, batch_size=64, threads=1)
    assert model.latents(val.q, val.qd, val.qdd)["total"].shape == (len(val), 2)


# -- non-parametric baselines -----------------------------------------------------------------
def test_knn_chooses_k_on_the_validation_part():
    from sklearn.neighbors import KNeighborsRegressor

    smooth = _table(1500, 2)
    tr, val, _ = train.split_for_training(smooth, train.TrainConfig(validation="rows"))
    model = train.fit_knn(tr, val)
    x = np.concatenate([tr.q, tr.qd, tr.qdd], axis=1)
    xv = np.concatenate([val.q, val.qd, val.qdd], axis=1)
    mean, std = x.mean(0), x.std(0)
    scores = {(k, w): np.mean(nmse_per_joint(
        KNeighborsRegressor(n_neighbors=k, weights=w).fit((x - mean) / std, tr.tau_m)
        .predict((xv - mean) / std), val.tau_m)) for k in train.KNN_KS
        for w in ("uniform", "distance")}
    assert min(scores, key=scores.get) == (model.k, model.weights)  # scikit-learn agrees
    assert model.validation_nmse == pytest.approx(min(scores.values()), rel=1e-9)
    rng = np.random.default_rng(0)
    noise = _table(1500, 2)
    noise = Dataset(t=noise.t, q=noise.q, qd=noise.qd, qdd=noise.qdd,
                    tau_m=rng.normal(size=noise.tau_m.shape))
    parts = train.split_for_training(noise, train.TrainConfig(validation="rows"))
    model = train.fit_knn(parts[0], parts[1])
    assert model.k >= 20  # pure noise: average as many as possible
    assert np.isnan(model.latents(noise.q, noise.qd, noise.qdd)["gravity"]).all()


def test_residual_helps_a_wrong_model_and_leaves_a_right_one():
    data = _table(1500, 2)
    tr, val, test = train.split_for_training(data, train.TrainConfig(validation="rows"))

    class Model:
        def __init__(self, gain):
            self.gain = gain

        def latents(self, q, qd, qdd):
            total = self.gain * np.sin(q) * np.array([1.0, 2.0])
            return {"total": total, "gravity": total, "friction": 0 * total}

    hybrid = train.fit_residual(Model(0.5), tr, val)  # half the torque is missing
    assert hybrid.k is not None and hybrid.validation_nmse < hybrid.base_validation_nmse
    pred = hybrid.latents(test.q, test.qd, test.qdd)
    assert np.mean(nmse_per_joint(pred["total"], test.tau_m)) < 0.01
    np.testing.assert_allclose(pred["gravity"], 0.5 * np.sin(test.q) * [1.0, 2.0])
    assert len(hybrid.blend) == 2 and all(0 <= b <= 1 for b in hybrid.blend)
    # sparse rows, a nearly right model: the physics' correction between neighbours
    # carries most of the weight, and the hybrid beats k-NN alone
    sparse = [p.select(np.arange(0, len(p), 15)) for p in (tr, val)]
    near = train.fit_residual(Model(0.9), *sparse)
    knn = train.fit_knn(*sparse)
    assert min(near.blend) > 0.5
    own = near.latents(test.q, test.qd, test.qdd)["total"]
    alone = knn.latents(test.q, test.qd, test.qdd)["total"]
    assert np.mean(nmse_per_joint(own, test.tau_m)) < 0.5 * np.mean(
        nmse_per_joint(alone, test.tau_m))
    exact = train.fit_residual(Model(1.0), tr, val)  # nothing to add
    assert exact.k is None and exact.validation_nmse == exact.base_validation_nmse
    np.testing.assert_array_equal(exact.latents(test.q, test.qd, test.qdd)["residual"], 0.0)


def test_mlp_residual_learns_what_the_physics_misses_and_only_there():
    data = _table(1500, 2)
    tr, val, test = train.split_for_training(data, train.TrainConfig(validation="rows"))

    class Model:  # joint 1 right, joint 0 missing half of its torque
        def latents(self, q, qd, qdd):
            total = np.sin(q) * np.array([0.5, 2.0])
            return {"total": total, "gravity": total, "friction": 0 * total}

    hybrid = train.fit_learned_residual(Model(), tr, val, lambda a, b: train.train_mlp(
        a, b, (32, 32), steps=1500, threads=1))
    assert hybrid.validation_nmse < 0.05 * hybrid.base_validation_nmse
    assert hybrid.weights[0] > 0.8 and all(0 <= w <= 1 for w in hybrid.weights)
    pred = hybrid.latents(test.q, test.qd, test.qdd)
    base = Model().latents(test.q, test.qd, test.qdd)["total"]
    before, after = (nmse_per_joint(x, test.tau_m) for x in (base, pred["total"]))
    assert after[0] < 0.05 * before[0]
    # the physics' latent terms are kept; the correction is reported beside them
    np.testing.assert_allclose(pred["gravity"], base)
    np.testing.assert_allclose(pred["total"], base + pred["residual"])
    # on the joint the physics has right, the correction stays a small part of its torque
    assert np.sqrt(np.mean(pred["residual"][:, 1] ** 2)) < 0.05 * np.sqrt(
        np.mean(test.tau_m[:, 1] ** 2))


def test_pick_per_joint_takes_each_joints_best_model_on_validation():
    """Two models each right on one joint: the per-joint pick is right on both, takes its
    columns from the right model, and ranks a k-NN residual by the validation scores it
    was chosen by (not by the validation rows it has since memorized)."""
    data = _table(1500, 2)
    tr, val, test = train.split_for_training(data, train.TrainConfig(validation="rows"))

    first, second = _SineModel([1.0, 0.5]), _SineModel([0.3, 2.0])  # right on joint 0, on joint 1
    picked = train.pick_per_joint({"first": first, "second": second}, val)
    assert picked.picks == [0, 1] and picked.names == ["first", "second"]
    pred = picked.latents(test.q, test.qd, test.qdd)["total"]
    np.testing.assert_allclose(pred, test.tau_m, atol=1e-9)
    assert picked.validation_nmse < 1e-12
    knn = train.fit_knn(tr, val)  # its validation rows are now its neighbours
    assert knn.validation_nmse_per_joint is not None
    assert min(knn.validation_nmse_per_joint) > 0
    picked = train.pick_per_joint({"knn": knn, "second": second}, val)
    assert picked.validation_nmse_per_joint[0] == pytest.approx(
        knn.validation_nmse_per_joint[0])
    with pytest.raises(DataError, match="at least one candidate"):
        train.pick_per_joint({}, val)


def test_the_benchmarks_per_joint_row_scores_the_per_joint_model():
    """The report's per-joint row, composed from the candidates' rows, has the scores of
    ``pick_per_joint``'s model on every part (error % overall included)."""
    from penndyn.metrics import joint_scores
    from penndyn.reproduce import real

    data = _table(900, 3, noise=0.05)
    tr, val, test = train.split_for_training(data, train.TrainConfig(validation="rows"))

    models = {"penn": _SineModel([1.0, 1.5, 3.3]), "penn+mlp": _SineModel([0.9, 2.0, 2.5]),
              "penn+gp": _SineModel([1.2, 1.0, 3.0])}
    seconds = {"penn": 1.0, "penn+mlp": 1.5, "penn+gp": 2.0}  # each includes the PENN's
    rows = [real._row(name, m, seconds[name], (tr, val), test) for name, m in models.items()]
    (composite,) = real._per_joint_rows(rows, (tr, val), test)
    picked = train.pick_per_joint(models, val)
    assert composite["per_joint_picks"] == picked.names
    assert len(set(picked.names)) > 1  # a real mix of models
    for part, d in (("train", tr), ("validation", val), ("test", test)):
        want = joint_scores(picked.latents(d.q, d.qd, d.qdd)["total"], d.tau_m)
        assert composite[part]["error_percent"] == pytest.approx(want["error_percent"],
                                                                 rel=1e-9)
        np.testing.assert_allclose(composite[part]["nmse_per_joint"], want["nmse_per_joint"])
    assert composite["train_seconds"] == pytest.approx(2.5)  # the PENN once, each hybrid


def test_sparse_gp_fits_a_smooth_function():
    data = _table(600, 2, noise=0.01)
    tr, val, test = train.split_for_training(data, train.TrainConfig(validation="rows"))
    model = train.fit_sparse_gp(tr, val, inducing=32, iterations=60, threads=1)
    pred = model.latents(test.q, test.qd, test.qdd)["total"]
    assert np.max(nmse_per_joint(pred, test.tau_m)) < 0.02
    assert all(1 <= i <= 60 for i in model.iterations)
    with pytest.raises(DataError, match="inducing"):
        train.fit_sparse_gp(tr, val, inducing=0)


def test_gp_blend_takes_the_physics_detail_the_gp_smooths_away():
    """The GP conditioned on the measured torque again is the GP; with a model that
    knows a fast term the GP smooths, the blend takes it (b near 1, far better than the
    GP); with a model of noise, b near 0 and the blend is the GP."""
    fast = _table(900, 2, noise=0.01, fn=lambda q: np.sin(q) + 0.3 * np.sin(9 * q))
    tr, val, test = train.split_for_training(fast, train.TrainConfig(validation="rows"))
    gp = train.fit_sparse_gp(tr, val, inducing=16, iterations=40, threads=1)
    np.testing.assert_allclose(gp.with_targets(tr.tau_m).predict(test.q, test.qd, test.qdd),
                               gp.predict(test.q, test.qd, test.qdd), rtol=1e-9, atol=1e-9)

    class Truth:
        def latents(self, q, qd, qdd):
            total = (np.sin(q) + 0.3 * np.sin(9 * q)) * np.arange(1, 3)
            return {"total": total, "gravity": total, "friction": 0 * total}

    class Noise:
        def latents(self, q, qd, qdd):
            total = np.random.default_rng(len(q)).normal(size=q.shape) * 5
            return {"total": total, "gravity": total, "friction": 0 * total}

    alone = nmse_per_joint(gp.predict(test.q, test.qd, test.qdd), test.tau_m)
    good = train.fit_gp_blend(Truth(), tr, val, gp)
    assert min(good.blend) > 0.9
    blended = nmse_per_joint(good.latents(test.q, test.qd, test.qdd)["total"], test.tau_m)
    assert np.all(blended < 0.2 * alone)
    bad = train.fit_gp_blend(Noise(), tr, val, gp)
    assert max(bad.blend) < 0.1
    noisy = nmse_per_joint(bad.latents(test.q, test.qd, test.qdd)["total"], test.tau_m)
    assert np.all(noisy < 1.5 * alone + 1e-3)
    with pytest.raises(DataError, match="not fitted on these"):
        train.fit_gp_blend(Truth(), val, tr, gp)


def test_gzip_csv_reads_like_the_csv(tmp_path):
    data = _table(50, 2)
    plain = write_csv(data, tmp_path / "log.csv")
    packed = tmp_path / "log.csv.gz"
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    a, b = read_csv(plain, 2), read_csv(packed, 2)
    np.testing.assert_array_equal(a.tau_m, b.tau_m)
    np.testing.assert_array_equal(a.q, b.q)
    broken = tmp_path / "broken.csv.gz"
    broken.write_bytes(gzip.compress(plain.read_bytes())[:40])
    with pytest.raises(DataError):
        read_csv(broken, 2)


# -- the benchmark ----------------------------------------------------------------------------
def _folder(root: Path, name: str, urdf: bool) -> Path:
    """A data set folder like the shipped ones: a simulated two-link arm's log as CSV with
    the shipped files' columns (no time column, a rate in dataset.json)."""
    folder = root / name
    folder.mkdir(parents=True)
    text = arm_urdf("arm", (0.2, 0.2), (1.0, 0.5), 0.02, "zy", (-3, -2), (3, 2), (0.1, 0.1))
    (root / "arm.urdf").write_text(text)
    robot = robots.load(str(root / "arm.urdf"))
    if urdf:
        (folder / "robot.urdf").write_text(text)
    for stem, seed in (("train", 0), ("test", 1)):
        refs = sim.random_trajectories(robot, 1, 8.0, "mixed", seed)
        log = sim.simulate(robot, refs, 8.0, 50.0, seed=seed)
        cols = {f"q_{j + 1}": log.q[:, j] for j in range(2)}
        cols |= {f"qd_{j + 1}": log.qd[:, j] for j in range(2)}
        cols |= {f"qdd_{j + 1}": log.qdd[:, j] for j in range(2)}
        cols |= {f"tau_{j + 1}": log.tau_m[:, j] for j in range(2)}
        lines = [",".join(cols)] + [",".join(f"{v:.9g}" for v in row)
                                    for row in np.stack(list(cols.values()), axis=1)]
        (folder / f"{stem}.csv").write_text("\n".join(lines) + "\n")
    spec = {"dof": 2, "rate": 50.0, "given_split": "rows", "description": "a test arm",
            "columns": {"q": "q_{i}", "qd": "qd_{i}", "qdd": "qdd_{i}", "tau_m": "tau_{i}"}}
    (folder / "dataset.json").write_text(json.dumps(spec))
    return folder


@pytest.fixture(scope="module")
def real_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("real")
    _folder(root / "sets", "arm-urdf", urdf=True)
    return root


@pytest.mark.slow  # over 10 s on 2 idle cores
def test_reproduce_real_quick(capsys, real_root):
    out = real_root / "report"
    argv = ["reproduce", "real", "--quick", "--data", str(real_root / "sets"), "--threads",
            "1", "--out", str(out)]
    assert main(argv) == 0
    payload = json.loads((out / "real.json").read_text())
    assert [r["split"] for r in payload["results"]] == ["given", "segments"]
    given = payload["results"][0]
    methods = [row["method"] for row in given["rows"]]
    for m in ("penn", "penn+knn", "penn+mlp", "penn+gp", "penn+gp-blend", "penn+mlp+gp-blend",
              "penn+mlp+knn", "penn-chain", "penn-chain+knn", "penn-chain+mlp", "penn-chain+gp",
              "penn-chain+gp-blend", "penn-chain+mlp+gp-blend", "penn-chain+mlp+knn", "mlp",
              "least-squares", "knn", "gp"):
        assert m in methods
    for row in given["rows"]:
        if row["method"].endswith(("+mlp", "+gp")):
            assert len(row["residual_weights"]) == 2
            assert all(0 <= w <= 1 for w in row["residual_weights"])
    tspenn = next(row for row in given["rows"] if row["method"] == "tspenn")
    assert "skipped" in tspenn or "test" in tspenn
    # the MLP: each width tried, the one of lowest validation kept; the network PENN:
    # each width and friction model
    mlp = next(r for r in given["rows"] if r["method"] == "mlp")
    tried = mlp["width_validation_nmse"]
    assert set(tried) == {"8", "16"}
    assert mlp["as_large_as_penn_of"] == [int(min(tried, key=tried.get))] * 4
    penn = next(r for r in given["rows"] if r["method"] == "penn")
    tried = penn["candidate_validation_nmse"]
    assert set(tried) == {"8 structured", "8 network", "16 structured", "16 network"}
    width, head = min(tried, key=tried.get).split()
    assert penn["hidden"] == [int(width)] * 4 and penn["friction_head"] == head
    assert penn["validation"]["nmse"] == pytest.approx(min(tried.values()))
    # the GP row and the GP blends share one GP: the blend's b = 0 would be the GP itself
    blend = next(r for r in given["rows"] if r["method"] == "penn+gp-blend")
    assert len(blend["gp_blend"]) == 2 and all(0 <= b <= 1 for b in blend["gp_blend"])
    # the residual MLP: each width the alternative MLP is tried at, the best on validation
    residual = next(r for r in given["rows"] if r["method"] == "penn+mlp")
    tried = residual["residual_width_validation_nmse"]
    assert set(tried) == {"8", "16"}
    assert residual["residual_as_large_as_penn_of"] == [int(min(tried, key=tried.get))] * 4
    assert residual["selection_nmse"] == pytest.approx(min(tried.values()))
    chained = next(r for r in given["rows"] if r["method"] == "penn+mlp+gp-blend")
    assert len(chained["gp_blend"]) == 2 and chained["train_seconds"] >= residual["train_seconds"]
    # k-NN on PENN plus its MLP residual: the neighbours' torque corrected by that model
    knn_chained = next(r for r in given["rows"] if r["method"] == "penn+mlp+knn")
    assert knn_chained["train_seconds"] >= residual["train_seconds"]
    assert knn_chained["residual_k"] is None or len(knn_chained["blend"]) == 2
    # the per-joint pick: each joint from the candidate of lowest validation nMSE there
    for base in ("penn", "penn-chain"):
        composite = next(r for r in given["rows"] if r["method"] == base + "+per-joint")
        group = {r["method"]: r for r in given["rows"] if r["method"] in composite["candidates"]}
        assert base in group and len(group) >= 5
        assert base + "+knn" in group  # a fresh k-NN residual has its selection scores
        for j, name in enumerate(composite["per_joint_picks"]):
            scores = {m: r["selection_nmse_per_joint"][j] for m, r in group.items()}
            assert scores[name] == min(scores.values())
            assert composite["test"]["nmse_per_joint"][j] == group[name]["test"][
                "nmse_per_joint"][j]
        assert composite["selection_nmse"] <= min(r["selection_nmse"] for r in group.values()
                                                  if "+knn" not in r["method"]) + 1e-12
    # the stack: per joint convex weights over the model, its hybrids and the black boxes
    # (the alternatives' own MLP, GP and k-NN), no worse on validation than any of them
    for base in ("penn", "penn-chain"):
        stack = next(r for r in given["rows"] if r["method"] == base + "+stack")
        weights = np.array(list(stack["stack_weights"].values()))  # (parts, joints)
        assert np.all(weights > 0) or np.all(weights.max(axis=1) > 0)
        np.testing.assert_allclose(weights.sum(axis=0), 1.0, atol=1e-9)
        parts = {m: r for m, r in ((r["method"], r) for r in given["rows"])
                 if m.split("+")[0] == base and not m.endswith(("+per-joint", "+stack"))}
        physics = sum(np.array(w) for n, w in stack["stack_weights"].items() if n in parts)
        np.testing.assert_allclose(stack["physics_share"], physics if np.ndim(physics)
                                   else [0.0, 0.0], atol=1e-9)
        assert set(stack["stack_weights"]) <= set(parts) | {"mlp", "gp", "knn"}
        for m, r in [*parts.items(), *((m, r) for r in given["rows"] if (m := r["method"])
                                       in ("mlp", "gp"))]:
            assert stack["selection_nmse"] <= r["selection_nmse"] * 1.001 + 1e-12, m
    # held-out segments: the stack mixes in the MLP and the GP, not k-NN (no neighbours
    # on stretches the log never visited); the journal says which, so a changed rule refits
    segments = payload["results"][1]
    for base in ("penn", "penn-chain"):
        stack = next(r for r in segments["rows"] if r["method"] == base + "+stack")
        assert "knn" not in stack["stack_weights"]
        np.testing.assert_allclose(np.array(list(stack["stack_weights"].values())).sum(axis=0),
                                   1.0, atol=1e-9)
    stacked = {(r["split"], r["job"]): r["settings"]["stack"]
               for r in map(json.loads, (out / "real.jsonl").read_text().splitlines())
               if r["job"] in ("penn", "penn-chain")}
    assert stacked == {("given", "penn"): "the best physics part and the black boxes",
                       ("given", "penn-chain"): "the best physics part and the black boxes",
                       ("segments", "penn"): "the best physics part and the black boxes, "
                       "but k-NN", ("segments", "penn-chain"): "the best physics part and the "
                       "black boxes, but k-NN"}
    assert "hidden" not in next(r for r in given["rows"] if r["method"] == "penn-chain")
    for row in given["rows"]:
        if "test" in row:
            assert len(row["test"]["nmse_per_joint"]) == 2
            assert len(row["stretch"][0]) == 2
    v = given["verdict"]
    assert v["best"] in methods and "every_alternative_every_joint" in v
    assert "chain_at_or_below_least_squares" in v
    # the scores are those of the predictions: least squares on a log whose model class
    # it contains is exact up to the noise
    ls = next(row for row in given["rows"] if row["method"] == "least-squares")
    assert ls["test"]["nmse"] < 0.05
    assert "quick mode" in (out / "real.md").read_text()
    for name in ("real.png", "real-arm-urdf.png", "real.csv", "real.jsonl"):
        assert (out / name).stat().st_size > 0
    # resumed from the journal: the same report, nothing refitted
    lines = (out / "real.jsonl").read_text().count("\n")
    assert main(argv) == 0
    assert (out / "real.jsonl").read_text().count("\n") == lines
    again = json.loads((out / "real.json").read_text())
    assert again["results"][0]["rows"] == payload["results"][0]["rows"]


@pytest.mark.parametrize("damage, message", [
    ("no test", "has no test.csv"),
    ("dof", "more joints than dof"),
    ("columns", "tau"),
    ("urdf", "its chain does not match the data"),
    ("spec", "unknown key"),
])
def test_reproduce_real_bad_folder_is_one_line(capsys, tmp_path, real_root, damage, message):
    import shutil

    folder = tmp_path / "sets" / "arm"
    shutil.copytree(real_root / "sets" / "arm-urdf", folder)
    spec = json.loads((folder / "dataset.json").read_text())
    if damage == "no test":
        (folder / "test.csv").unlink()
    elif damage == "dof":
        spec["dof"] = 1
    elif damage == "columns":
        text = (folder / "train.csv").read_text().replace("tau_2", "torque_2", 1)
        (folder / "train.csv").write_text(text)
    elif damage == "urdf":
        text = arm_urdf("one", (0.2,), (1.0,), 0.02, "z", (-3,), (3,), (0,))
        (folder / "robot.urdf").write_text(text)
    else:
        spec["rte"] = 50
    (folder / "dataset.json").write_text(json.dumps(spec))
    out = tmp_path / "report"
    status = main(["reproduce", "real", "--quick", "--data", str(tmp_path / "sets"),
                   "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 2
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()  # nothing written


def test_reproduce_real_options_are_checked(capsys, tmp_path):
    assert main(["reproduce", "real", "--quick", "--splits", "speed", "--data",
                 str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert main(["reproduce", "arms", "--quick", "--data", str(tmp_path)]) == 2
    assert main(["reproduce", "real", "--quick", "--data", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert "unknown split" in err and "--data applies to reproduce real" in err
    assert "folder not found" in err
    assert main(["train", "x.npz", "--model", "penn", "--out", str(tmp_path / "m"),
                 "--steps", "10", "--epochs", "3"]) == 2
    assert "--steps or as --epochs, not both" in capsys.readouterr().err


@pytest.mark.parametrize("method", ["knn", "mlp", "gp", "least-squares"])
def test_baseline_test_file_save_and_evaluate(capsys, tmp_path, friction_robot, method):
    refs = sim.random_trajectories(friction_robot, 3, 4.0, "mixed", seed=5)
    data = sim.simulate(friction_robot, refs, 4.0, rate=50.0, seed=5)
    held = sim.simulate(friction_robot, sim.random_trajectories(friction_robot, 1, 4.0,
                                                                "mixed", seed=6),
                        4.0, rate=50.0, seed=6)
    data.save(tmp_path / "d.npz")
    held.save(tmp_path / "held.npz")
    extra = {"knn": [], "mlp": ["--steps", "20", "--hidden", "8"],
             "gp": ["--inducing", "8", "--gp-iterations", "3"], "least-squares": []}[method]
    out = tmp_path / "model"
    argv = ["baseline", str(tmp_path / "d.npz"), "--method", method, "--test",
            str(tmp_path / "held.npz"), "--save", str(out), "--threads", "1",
            "--json", str(tmp_path / "b.json"), *extra]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "nMSE per joint" in text and "saved to" in text
    info = json.loads((tmp_path / "b.json").read_text())
    assert info["test_samples"] == len(held)  # scored on the given file
    assert info["train_samples"] + info["validation_samples"] == len(data)
    assert len(info["nmse_per_joint"]) == 3
    # the saved model predicts what the fitted one did
    assert main(["evaluate", str(out), str(tmp_path / "held.npz"), "--json",
                 str(tmp_path / "e.json")]) == 0
    again = json.loads((tmp_path / "e.json").read_text())
    np.testing.assert_allclose(again["nmse_per_joint"], info["nmse_per_joint"], rtol=1e-5,
                               atol=1e-9)
    if method == "least-squares":
        assert info["nmse"] < 1e-6  # its model class holds the truth
    capsys.readouterr()
    assert main(argv) == 2  # a baseline is there: not replaced without --force
    assert "--force" in capsys.readouterr().err
    assert main([*argv, "--force"]) == 0
    # a folder penndyn did not write is refused before any work, and left as it was
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main([*argv, "--save", str(mine)]) == 2  # the last --save counts
    assert "did not write" in capsys.readouterr().err
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]


def test_baseline_options_that_do_not_apply(capsys, tmp_path, friction_data):
    friction_data.save(tmp_path / "d.npz")
    assert main(["baseline", str(tmp_path / "d.npz"), "--method", "knn", "--steps", "3"]) == 2
    assert "--steps applies to --method mlp" in capsys.readouterr().err
    assert main(["baseline", str(tmp_path / "d.npz"), "--method", "knn", "--test",
                 str(tmp_path / "missing.npz")]) == 2


def test_static_tolerances_follow_the_logs_noise(capsys, tmp_path, friction_robot):
    from penndyn.data import static_tolerances

    refs = sim.random_trajectories(friction_robot, 2, 10.0, "via", seed=2, hold=0.8)
    clean = sim.simulate(friction_robot, refs, 10.0, rate=200.0, seed=2)
    chosen = static_tolerances(clean)
    assert (chosen["speed_tol"], chosen["accel_tol"]) == (1e-3, 1e-2)  # the floor
    assert not chosen["from_noise"]
    noisy = sim.simulate(friction_robot, refs, 10.0, rate=200.0, seed=2,
                         noise=sim.Noise(qd=0.003, qdd=0.03))
    chosen = static_tolerances(noisy)
    # 4 sigma of the noise, estimated from the log alone (within 20 %)
    assert chosen["from_noise"]
    assert chosen["speed_tol"] == pytest.approx(4 * 0.003, rel=0.2)
    assert chosen["accel_tol"] == pytest.approx(4 * 0.03, rel=0.2)
    fixed = int(noisy.static_mask(1e-3, 1e-2).sum())
    found = int(noisy.static_mask(chosen["speed_tol"], chosen["accel_tol"]).sum())
    truth = int(clean.static_mask(1e-3, 1e-2).sum())
    assert fixed < 0.01 * truth and found > 0.5 * truth  # the holds are found again
    # penndyn train's default says what it chose, and TS-PENN trains on the noisy log
    noisy.save(tmp_path / "n.npz")
    assert main(["train", str(tmp_path / "n.npz"), "--model", "tspenn", "--epochs", "1",
                 "--static-epochs", "1", "--refine-epochs", "0", "--threads", "1",
                 "--out", str(tmp_path / "m")]) == 0
    out = capsys.readouterr().out
    assert f"|qd| <= {chosen['speed_tol']:g} rad/s" in out and "noise std" in out
    assert main(["data", "info", str(tmp_path / "n.npz")]) == 0
    assert f"|qd| <= {chosen['speed_tol']:g} rad/s" in capsys.readouterr().out
