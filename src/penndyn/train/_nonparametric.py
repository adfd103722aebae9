"""The literature's non-parametric baselines on inverse-dynamics logs, and a physics model
with a non-parametric residual.

* ``fit_knn``: scikit-learn's ``KNeighborsRegressor`` on the standardized state
  (q, qd, qdd); k and the weighting (uniform or by inverse distance) chosen by the mean
  nMSE on the validation part.
* ``fit_sparse_gp``: a sparse Gaussian process per joint (GPyTorch's SGPR, the
  inducing-point kernel of Titsias 2009) with an ARD RBF kernel on the standardized
  state, hyper-parameters and inducing points fitted by Adam on the exact marginal
  likelihood; the iterate with the lowest validation nMSE is kept.
* ``fit_residual``: a trained model (a PENN, say) plus k nearest neighbours on its
  residual tau_m - model(q, qd, qdd): the semi-parametric model of Nguyen-Tuong and
  Peters (2010), physics where data are sparse, the log's own detail where they are
  dense. k is chosen on the validation part, and "no residual" is one of the choices,
  so that the residual is used only where it helps there. The physics model's latent
  terms (g, f) are kept as they are; the residual is reported beside them.
* ``fit_gp_blend``: a sparse GP of the torque corrected by a trained model, per joint
  tau_j = gp(tau)_j + b_j (model_j - gp(model)_j), gp(model) the same GP (the torque's
  hyper-parameters and inducing points) given the model's torque at the training
  states: the model's detail beyond what the GP smooths, b_j in [0, 1] chosen on the
  validation part (0: the GP alone; 1: model plus the GP of its residual).
* ``pick_per_joint``: per joint, the model of lowest validation nMSE on that joint
  among candidates (a PENN and its hybrids, say): each joint's torque is its own
  regression, and the best model of one joint is not always the best of another.
* ``fit_learned_residual``: the same model plus a learned model (an MLP, a sparse GP)
  of its residual, weighted per joint by b_j in [0, 1] chosen on the validation part
  (b = 0: the physics alone on that joint): a smooth correction for test states away
  from the training states (other motions), where neighbours have none near.
* ``fit_stack``: per joint, a convex combination of candidates (a PENN, its hybrids and
  black-box models of the torque), the weights by non-negative least squares on the
  candidates' out-of-sample predictions of the validation part (Breiman's stacked
  regression, 1996): models whose errors differ average them out.

Every model has ``latents(q, qd, qdd)`` (numpy in, N m out) like the other baselines.
"""

from __future__ import annotations

import copy
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from penndyn._seeding import keeps_global_rng
from penndyn.data import Dataset
from penndyn.errors import DataError
from penndyn.metrics import nmse_per_joint
from penndyn.models import LagrangianModel, predict

#: The k tried by ``fit_knn`` (those above the training set's size are dropped).
KNN_KS = (1, 2, 3, 4, 5, 7, 10, 15, 20, 30, 50)
KNN_WEIGHTS = ("uniform", "distance")


def _states(data: Dataset) -> np.ndarray:
    return np.concatenate([data.q, data.qd, data.qdd], axis=1)


@dataclass
class _Standardizer:
    mean: np.ndarray
    std: np.ndarray

    @staticmethod
    def of(x: np.ndarray) -> _Standardizer:
        std = x.std(axis=0)
        return _Standardizer(x.mean(axis=0), np.where(std > 0, std, 1.0))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return (x - self.mean) / self.std


def base_latents(model: Any, q, qd, qdd) -> dict[str, np.ndarray]:
    """The latent terms (N m) of a LagrangianModel or of any model with ``latents``."""
    if isinstance(model, LagrangianModel):
        return predict(model, q, qd, qdd)
    return model.latents(q, qd, qdd)


def _black_box(total: np.ndarray) -> dict[str, np.ndarray]:
    nan = np.full_like(total, np.nan)
    return {"inertia": nan, "coriolis": nan, "gravity": nan, "friction": nan, "total": total}


def _check_parts(train_set: Dataset, val_set: Dataset) -> None:
    if train_set.dof != val_set.dof:
        raise DataError(f"training and validation parts have {train_set.dof} and "
                        f"{val_set.dof} joints")
    if len(train_set) < 2:
        raise DataError(f"a non-parametric model needs >= 2 training samples, got "
                        f"{len(train_set)}")


# -- k nearest neighbours -------------------------------------------------------------------
@dataclass
class KNNModel:
    """k nearest neighbours on the standardized (q, qd, qdd); ``total`` only."""

    regressor: Any  # sklearn.neighbors.KNeighborsRegressor
    scale: _Standardizer
    k: int
    weights: str
    validation_nmse: float
    fit_seconds: float = 0.0
    rows: np.ndarray | None = None  # the scaled states the neighbours are drawn from
    targets: np.ndarray | None = None  # their torques (N m)
    #: per joint, the validation nMSE k was chosen by (before the validation rows joined)
    validation_nmse_per_joint: list[float] | None = None
    #: the prediction of the validation rows that score is of (N m); from the fit, not saved
    validation_prediction: np.ndarray | None = field(default=None, repr=False)

    def predict(self, q, qd, qdd) -> np.ndarray:
        x = self.scale(np.concatenate([q, qd, qdd], axis=1))
        return np.asarray(self.regressor.predict(x), np.float64).reshape(len(x), -1)

    def latents(self, q, qd, qdd) -> dict[str, np.ndarray]:
        """total (N m); the other latent terms are NaN (a black box has none)."""
        return _black_box(self.predict(q, qd, qdd))


def _neighbour_mean(dist: np.ndarray, idx: np.ndarray, y: np.ndarray, k: int,
                    weights: str) -> np.ndarray:
    """The prediction of k-NN from the ``k`` nearest of precomputed neighbours, as
    scikit-learn's ``KNeighborsRegressor`` makes it."""
    d, i = dist[:, :k], idx[:, :k]
    if weights == "uniform":
        return y[i].mean(axis=1)
    inv = 1.0 / np.maximum(d, 1e-12)
    exact = d <= 1e-12  # as scikit-learn: an exact match takes all the weight
    inv = np.where(exact.any(axis=1, keepdims=True), exact.astype(float), inv)
    return np.einsum("bk,bkj->bj", inv, y[i]) / inv.sum(axis=1, keepdims=True)


def _neighbours(x: np.ndarray, xv: np.ndarray, ks) -> tuple[list[int], np.ndarray, np.ndarray]:
    """The k to try and one neighbour search for the largest of them."""
    from sklearn.neighbors import NearestNeighbors  # noqa: PLC0415

    ks = [k for k in ks if k <= len(x)] or [len(x)]
    dist, idx = NearestNeighbors(n_neighbors=max(ks)).fit(x).kneighbors(xv)
    return ks, dist, idx


def _regressor(x: np.ndarray, y: np.ndarray, k: int, weights: str):
    from sklearn.neighbors import KNeighborsRegressor  # noqa: PLC0415

    return KNeighborsRegressor(n_neighbors=min(k, len(x)), weights=weights).fit(x, y)


def fit_knn(train_set: Dataset, val_set: Dataset, ks=KNN_KS,
            weights=KNN_WEIGHTS) -> KNNModel:
    """k nearest neighbours with k and the weighting chosen on ``val_set``, then fitted
    on the training and validation rows together (what a user of k-NN would do: the
    validation rows are data too)."""
    _check_parts(train_set, val_set)
    started = time.perf_counter()
    scale = _Standardizer.of(_states(train_set))
    y, yv = train_set.tau_m, val_set.tau_m
    ks, dist, idx = _neighbours(scale(_states(train_set)), scale(_states(val_set)), ks)
    best = (math.inf, ks[0], weights[0], None, None)
    for k in ks:
        for w in weights:
            pred = _neighbour_mean(dist, idx, y, k, w)
            per_joint = nmse_per_joint(pred, yv)
            score = float(np.mean(per_joint))
            if score < best[0]:
                best = (score, k, w, per_joint, pred)
    score, k, w, per_joint, pred = best
    rows, targets = scale(np.concatenate([_states(train_set), _states(val_set)])), \
        np.concatenate([y, yv])
    return KNNModel(_regressor(rows, targets, k, w), scale, k, w, score,
                    time.perf_counter() - started, rows, targets,
                    [float(v) for v in per_joint], pred)


# -- sparse Gaussian process ----------------------------------------------------------------
@dataclass
class SparseGPModel:
    """One SGPR per joint on the standardized (q, qd, qdd); ``total`` only."""

    joints: list[Any]  # (model, likelihood) per joint, in eval mode
    scale: _Standardizer
    tau_mean: np.ndarray
    tau_std: np.ndarray
    inducing: int
    iterations: list[int]
    fit_seconds: float = 0.0

    def predict(self, q, qd, qdd, batch: int = 4096) -> np.ndarray:
        import gpytorch  # noqa: PLC0415

        x = torch.as_tensor(self.scale(np.concatenate([q, qd, qdd], axis=1)))
        out = np.empty((len(x), len(self.joints)))
        with torch.no_grad(), gpytorch.settings.fast_pred_var(), warnings.catch_warnings():
            # predicting at the training states themselves is fine (training-row errors)
            warnings.simplefilter("ignore", gpytorch.utils.warnings.GPInputWarning)
            for j, (model, _) in enumerate(self.joints):
                for i in range(0, len(x), batch):
                    out[i:i + batch, j] = model(x[i:i + batch]).mean.numpy()
        return out * self.tau_std + self.tau_mean

    def latents(self, q, qd, qdd) -> dict[str, np.ndarray]:
        """total (N m); the other latent terms are NaN (a black box has none)."""
        return _black_box(self.predict(q, qd, qdd))

    def with_targets(self, tau: np.ndarray) -> SparseGPModel:
        """The same GP (hyper-parameters, inducing points, scaling) conditioned on the
        torque ``tau`` (N m, one row per training state) instead of the measured one."""
        y = torch.as_tensor((np.asarray(tau, np.float64) - self.tau_mean) / self.tau_std)
        joints = []
        for j, (model, _) in enumerate(self.joints):
            twin = copy.deepcopy(model)
            twin.set_train_data(twin.train_inputs, y[:, j].contiguous(), strict=False)
            twin.eval()
            joints.append((twin, twin.likelihood))
        return replace(self, joints=joints)


def _sgpr(x: torch.Tensor, y: torch.Tensor, inducing: torch.Tensor):
    import gpytorch  # noqa: PLC0415

    class SGPR(gpytorch.models.ExactGP):
        def __init__(self):
            likelihood = gpytorch.likelihoods.GaussianLikelihood()
            super().__init__(x, y, likelihood)
            self.mean_module = gpytorch.means.ConstantMean()
            base = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[1]))
            self.covar_module = gpytorch.kernels.InducingPointKernel(
                base, inducing_points=inducing.clone(), likelihood=likelihood)

        def forward(self, z):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(z),
                                                             self.covar_module(z))

    model = SGPR()
    return model, model.likelihood


@keeps_global_rng
def fit_sparse_gp(train_set: Dataset, val_set: Dataset, inducing: int = 256,
                  iterations: int = 150, learning_rate: float = 0.05, check_every: int = 10,
                  seed: int = 0, threads: int = 2, progress=None) -> SparseGPModel:
    """A sparse GP per joint (``inducing`` points, started at random training states),
    ``iterations`` Adam steps on the marginal likelihood; per joint the iterate with
    the lowest validation MSE (checked every ``check_every`` steps) is kept. float64."""
    import gpytorch  # noqa: PLC0415

    _check_parts(train_set, val_set)
    if inducing < 1 or iterations < 1:
        raise DataError("the sparse GP needs inducing >= 1 and iterations >= 1")
    started = time.perf_counter()
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        scale = _Standardizer.of(_states(train_set))
        x = torch.as_tensor(scale(_states(train_set)))
        xv = torch.as_tensor(scale(_states(val_set)))
        tau_mean = train_set.tau_m.mean(axis=0)
        tau_std = np.where(train_set.tau_m.std(axis=0) > 0, train_set.tau_m.std(axis=0), 1.0)
        y = torch.as_tensor((train_set.tau_m - tau_mean) / tau_std)
        yv = torch.as_tensor((val_set.tau_m - tau_mean) / tau_std)
        gen = np.random.default_rng(seed)
        start = x[gen.choice(len(x), size=min(inducing, len(x)), replace=False)]
        joints, used = [], []
        for j in range(train_set.dof):
            torch.manual_seed(seed + j)
            model, likelihood = _sgpr(x, y[:, j], start)
            mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
            opt = torch.optim.Adam(model.parameters(), lr=learning_rate)
            best = (math.inf, None, 0)
            for it in range(1, iterations + 1):
                model.train()
                likelihood.train()
                opt.zero_grad()
                loss = -mll(model(x), y[:, j])
                loss.backward()
                opt.step()
                if it % check_every == 0 or it == iterations:
                    model.eval()
                    likelihood.eval()
                    with torch.no_grad(), gpytorch.settings.fast_pred_var():
                        err = float(torch.mean((model(xv).mean - yv[:, j]) ** 2))
                    if err < best[0]:
                        best = (err, {k: v.clone() for k, v in model.state_dict().items()}, it)
                if progress is not None:
                    progress(j, it)
            model.load_state_dict(best[1])
            model.eval()
            likelihood.eval()
            joints.append((model, likelihood))
            used.append(best[2])
        return SparseGPModel(joints, scale, tau_mean, tau_std, inducing, used,
                             time.perf_counter() - started)
    finally:
        torch.set_num_threads(previous)


# -- physics plus a non-parametric residual -------------------------------------------------
@dataclass
class ResidualModel:
    """``base`` (a LagrangianModel or any model with ``latents``) plus k-NN on its
    residual, per joint j: tau_j = knn(tau)_j + blend_j (base_j - knn(base)_j) (N m), the
    neighbours' torque corrected by the physics' change from them to the query state;
    blend 1 is the plain residual model base + knn(tau - base), 0 plain k-NN. ``residual``
    None: the validation part chose no residual, and the model is ``base`` alone."""

    base: Any
    residual: Any | None  # KNeighborsRegressor of (tau_m, base total) on scaled states
    scale: _Standardizer | None
    k: int | None
    weights: str | None
    blend: list[float] | None
    base_validation_nmse: float
    validation_nmse: float
    fit_seconds: float = 0.0
    #: per joint, the validation nMSE it was chosen by (before the validation rows joined
    #: the neighbours)
    validation_nmse_per_joint: list[float] | None = None
    rows: np.ndarray | None = None  # the scaled states the neighbours are drawn from
    targets: np.ndarray | None = None  # their (tau_m, base torque) (N m), (rows, 2 dof)
    #: the prediction of the validation rows those scores are of (N m); not saved
    validation_prediction: np.ndarray | None = field(default=None, repr=False)

    def latents(self, q, qd, qdd) -> dict[str, np.ndarray]:
        """The base model's latent terms; ``total`` with the residual added, and
        ``residual`` itself (N m)."""
        out = dict(base_latents(self.base, q, qd, qdd))
        total = out["total"]
        if self.residual is None:
            out["residual"] = np.zeros_like(total)
            return out
        x = self.scale(np.concatenate([q, qd, qdd], axis=1))
        both = np.asarray(self.residual.predict(x), np.float64).reshape(len(x), -1)
        dof = total.shape[1]
        new = both[:, :dof] + np.asarray(self.blend) * (total - both[:, dof:])
        out["residual"] = new - total
        out["total"] = new
        return out


def _blend(target: np.ndarray, neighbours: np.ndarray, base: np.ndarray,
           base_neighbours: np.ndarray) -> np.ndarray:
    """Per joint the weight in [0, 1] of the physics' correction that fits ``target``
    best in least squares."""
    r, d = target - neighbours, base - base_neighbours
    den = np.sum(d * d, axis=0)
    return np.clip(np.sum(r * d, axis=0) / np.where(den > 0, den, 1.0), 0.0, 1.0)


def _base_on_parts(base: Any, train_set: Dataset, val_set: Dataset):
    """``base``'s torque on the training and validation rows (N m), and its mean
    validation nMSE."""
    own = base_latents(base, train_set.q, train_set.qd, train_set.qdd)["total"]
    on_val = base_latents(base, val_set.q, val_set.qd, val_set.qdd)["total"]
    return own, on_val, float(np.mean(nmse_per_joint(on_val, val_set.tau_m)))


def fit_residual(base: Any, train_set: Dataset, val_set: Dataset,
                 ks=KNN_KS, weights=KNN_WEIGHTS) -> ResidualModel:
    """k-NN of the torque corrected by ``base`` (see ``ResidualModel``); k, the
    weighting, the blend per joint and whether to correct ``base`` at all chosen on
    ``val_set``; the neighbours then drawn from the training and validation rows."""
    _check_parts(train_set, val_set)
    started = time.perf_counter()
    own, on_val, base_score = _base_on_parts(base, train_set, val_set)
    yv = val_set.tau_m
    scale = _Standardizer.of(_states(train_set))
    ks, dist, idx = _neighbours(scale(_states(train_set)), scale(_states(val_set)), ks)
    targets = np.concatenate([train_set.tau_m, own], axis=1)
    dof = train_set.dof
    best = (math.inf, ks[0], weights[0], None, None, None)
    for k in ks:
        for w in weights:
            both = _neighbour_mean(dist, idx, targets, k, w)
            blend = _blend(yv, both[:, :dof], on_val, both[:, dof:])
            pred = both[:, :dof] + blend * (on_val - both[:, dof:])
            per_joint = nmse_per_joint(pred, yv)
            score = float(np.mean(per_joint))
            if score < best[0]:
                best = (score, k, w, blend, per_joint, pred)
    score, k, w, blend, per_joint, pred = best
    if not score < base_score:
        return ResidualModel(base, None, None, None, None, None, base_score, base_score,
                             time.perf_counter() - started,
                             [float(v) for v in nmse_per_joint(on_val, yv)],
                             validation_prediction=on_val)
    rows = scale(np.concatenate([_states(train_set), _states(val_set)]))
    both = np.concatenate([targets, np.concatenate([yv, on_val], 1)])
    return ResidualModel(base, _regressor(rows, both, k, w), scale, k, w,
                         [float(b) for b in blend], base_score, score,
                         time.perf_counter() - started, [float(v) for v in per_joint],
                         rows, both, pred)


@dataclass
class LearnedResidualModel:
    """``base`` plus a learned model of its residual, per joint j:
    tau_j = base_j + weight_j residual_j(q, qd, qdd) (N m), weight_j in [0, 1]."""

    base: Any
    residual: Any  # any model with latents(q, qd, qdd)["total"], fitted to tau_m - base
    weights: list[float]
    base_validation_nmse: float
    validation_nmse: float
    fit_seconds: float = 0.0

    def latents(self, q, qd, qdd) -> dict[str, np.ndarray]:
        """The base model's latent terms; ``total`` with the weighted residual added,
        and ``residual`` itself (N m)."""
        out = dict(base_latents(self.base, q, qd, qdd))
        extra = self.residual.latents(q, qd, qdd)["total"] * np.asarray(self.weights)
        out["residual"] = extra
        out["total"] = out["total"] + extra
        return out


def _residual_part(data: Dataset, base_total: np.ndarray) -> Dataset:
    return Dataset(t=data.t, q=data.q, qd=data.qd, qdd=data.qdd,
                   tau_m=data.tau_m - base_total, trajectory=data.trajectory)


def fit_learned_residual(base: Any, train_set: Dataset, val_set: Dataset,
                         learner: Callable[[Dataset, Dataset], Any]) -> LearnedResidualModel:
    """``learner(train, validation)`` (``train_mlp`` or ``fit_sparse_gp`` with their
    settings bound, say) fitted to ``base``'s residual tau_m - base, its weight per joint
    the least-squares one in [0, 1] on ``val_set`` (see ``LearnedResidualModel``)."""
    _check_parts(train_set, val_set)
    started = time.perf_counter()
    own, on_val, base_score = _base_on_parts(base, train_set, val_set)
    yv = val_set.tau_m
    model = learner(_residual_part(train_set, own), _residual_part(val_set, on_val))
    m = np.asarray(model.latents(val_set.q, val_set.qd, val_set.qdd)["total"], np.float64)
    w = _blend(yv, on_val, on_val + m, on_val)
    score = float(np.mean(nmse_per_joint(on_val + w * m, yv)))
    return LearnedResidualModel(base, model, [float(x) for x in w], base_score, score,
                                time.perf_counter() - started)


@dataclass
class GPBlendModel:
    """A sparse GP of the torque corrected by ``base``, per joint j:
    tau_j = gp(tau)_j + blend_j (base_j - gp(base)_j) (N m); ``gp_of_base`` is ``gp``
    conditioned on the base's torque at the training states (``with_targets``)."""

    base: Any
    gp: SparseGPModel
    gp_of_base: SparseGPModel
    blend: list[float]
    base_validation_nmse: float
    validation_nmse: float
    fit_seconds: float = 0.0

    def latents(self, q, qd, qdd) -> dict[str, np.ndarray]:
        """The base model's latent terms; ``total`` the blend, ``residual`` its change
        from the base (N m)."""
        out = dict(base_latents(self.base, q, qd, qdd))
        total = out["total"]
        new = self.gp.predict(q, qd, qdd) + np.asarray(self.blend) * (
            total - self.gp_of_base.predict(q, qd, qdd))
        out["residual"] = new - total
        out["total"] = new
        return out


def fit_gp_blend(base: Any, train_set: Dataset, val_set: Dataset, gp: SparseGPModel
                 ) -> GPBlendModel:
    """``gp`` (``fit_sparse_gp`` on ``train_set``'s torque) corrected by ``base`` (see
    ``GPBlendModel``), the blend per joint the least-squares one in [0, 1] on
    ``val_set``."""
    _check_parts(train_set, val_set)
    if len(gp.joints) != train_set.dof or \
            gp.joints[0][0].train_inputs[0].shape[0] != len(train_set):
        raise DataError("the GP was not fitted on these training rows")
    started = time.perf_counter()
    own, on_val, base_score = _base_on_parts(base, train_set, val_set)
    of_base = gp.with_targets(own)
    smooth, smooth_base = (g.predict(val_set.q, val_set.qd, val_set.qdd)
                           for g in (gp, of_base))
    blend = _blend(val_set.tau_m, smooth, on_val, smooth_base)
    score = float(np.mean(nmse_per_joint(smooth + blend * (on_val - smooth_base),
                                         val_set.tau_m)))
    return GPBlendModel(base, gp, of_base, [float(b) for b in blend], base_score, score,
                        time.perf_counter() - started)


# -- a model per joint ----------------------------------------------------------------------
@dataclass
class PerJointModel:
    """Per joint j, the torque of ``models[picks[j]]`` (N m): the choice of a model per
    joint (``pick_per_joint``); ``names`` say which."""

    models: list[Any]
    picks: list[int]
    names: list[str]
    validation_nmse_per_joint: list[float]

    @property
    def validation_nmse(self) -> float:
        return float(np.mean(self.validation_nmse_per_joint))

    def latents(self, q, qd, qdd) -> dict[str, np.ndarray]:
        """``total`` only (N m): the joints come from different models."""
        used = sorted(set(self.picks))
        totals = {i: base_latents(self.models[i], q, qd, qdd)["total"] for i in used}
        out = np.stack([totals[i][:, j] for j, i in enumerate(self.picks)], axis=1)
        return _black_box(out)


def pick_per_joint(candidates: dict[str, Any], val_set: Dataset) -> PerJointModel:
    """Per joint, the candidate of lowest validation nMSE on that joint. A candidate that
    has ``validation_nmse_per_joint`` (k-NN and the k-NN residual: the scores they were
    chosen by, before their validation rows joined the neighbours) is ranked by it, the
    others by their prediction of ``val_set``."""
    if not candidates:
        raise DataError("pick_per_joint needs at least one candidate model")
    names, models = list(candidates), list(candidates.values())
    scores = []
    for model in models:
        own = getattr(model, "validation_nmse_per_joint", None)
        if own is None:
            pred = base_latents(model, val_set.q, val_set.qd, val_set.qdd)["total"]
            own = nmse_per_joint(pred, val_set.tau_m)
        scores.append(np.asarray(own, np.float64))
    table = np.stack(scores)
    if table.shape[1] != val_set.dof:
        raise DataError(f"the candidates score {table.shape[1]} joints, the validation part "
                        f"has {val_set.dof}")
    picks = [int(i) for i in np.argmin(table, axis=0)]
    return PerJointModel(models, picks, [names[i] for i in picks],
                         [float(table[i, j]) for j, i in enumerate(picks)])


# -- a stack of models ------------------------------------------------------------------------
#: Weights below this are dropped (and the rest renormalized): a candidate that no joint
#: weighs is not kept.
STACK_MIN_WEIGHT = 1e-3


@dataclass
class StackModel:
    """Per joint j, tau_j = sum_c weights[j][c] models[c](q, qd, qdd)_j (N m), the weights
    of a joint >= 0 summing to 1 (``fit_stack``); ``names`` say what each model is, and
    ``models[c]`` is None where no joint weighs it."""

    models: list[Any]
    names: list[str]
    weights: list[list[float]]  # (dof, candidates)
    validation_nmse_per_joint: list[float]
    fit_seconds: float = 0.0

    @property
    def validation_nmse(self) -> float:
        return float(np.mean(self.validation_nmse_per_joint))

    def latents(self, q, qd, qdd) -> dict[str, np.ndarray]:
        """``total`` only (N m): each joint mixes models."""
        w = np.asarray(self.weights, np.float64)
        out = np.zeros((len(q), w.shape[0]))
        for c in np.flatnonzero(w.max(axis=0) > 0):
            out += w[:, c] * base_latents(self.models[c], q, qd, qdd)["total"]
        return _black_box(out)


def _convex_least_squares(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """w >= 0 with sum(w) = 1 minimizing ||a w - b||: non-negative least squares with the
    sum held by a heavily weighted extra row."""
    from scipy.optimize import nnls  # noqa: PLC0415

    big = 1e3 * max(float(np.linalg.norm(a)), float(np.linalg.norm(b)), 1.0)
    w, _ = nnls(np.vstack([a, np.full(a.shape[1], big)]), np.append(b, big))
    w = np.where(w >= STACK_MIN_WEIGHT, w, 0.0)
    return w / w.sum() if w.sum() > 0 else np.eye(a.shape[1])[0]


def fit_stack(candidates: dict[str, Any], val_set: Dataset,
              best_of: list[str] | None = None) -> StackModel:
    """Per joint, the convex combination of ``candidates`` (name: fitted model) that
    predicts ``val_set``'s torque best in least squares (see ``StackModel``). Each
    candidate's out-of-sample prediction of the validation rows is used: a k-NN's (and a
    k-NN residual's) from before its validation rows joined the neighbours
    (``validation_prediction``), the others' own. The stack's validation nMSE is of the
    weights it was fitted by, so it is optimistic by the few weights it chose.

    ``best_of``: names of candidates of which only the one of lowest mean validation nMSE
    (out of sample, as above) is stacked; the others get weight 0. Many close candidates
    (a model and its hybrids) let the weights fit the validation part's noise: on the
    SARCOS log's held-out segments twelve parts scored 0.0253 on test (joint 6 0.0913),
    the best hybrid and three black boxes 0.0251 (joint 6 0.0896)."""
    if not candidates:
        raise DataError("fit_stack needs at least one candidate model")
    unknown = sorted(set(best_of or ()) - set(candidates))
    if unknown:
        raise DataError(f"fit_stack's best_of names {', '.join(unknown)}, which are not "
                        f"candidates")
    started = time.perf_counter()
    names, models = list(candidates), list(candidates.values())
    preds = []
    for model in models:
        own = getattr(model, "validation_prediction", None)
        if own is None:
            own = base_latents(model, val_set.q, val_set.qd, val_set.qdd)["total"]
        own = np.asarray(own, np.float64)
        if own.shape != val_set.tau_m.shape:
            raise DataError(f"a candidate predicts {own.shape[1]} joints on "
                            f"{own.shape[0]} rows; the validation part has "
                            f"{val_set.tau_m.shape[1]} joints on {len(val_set)} rows")
        preds.append(own)
    p = np.stack(preds, axis=2)  # (rows, dof, candidates)
    y = np.asarray(val_set.tau_m, np.float64)
    kept = np.ones(len(names), bool)
    if best_of:
        group = [names.index(n) for n in best_of]
        score = [float(np.mean(nmse_per_joint(p[:, :, c], y))) for c in group]
        kept[group] = False
        kept[group[int(np.argmin(score))]] = True
    weights = np.zeros((val_set.dof, len(names)))
    for j in range(val_set.dof):
        weights[j, kept] = _convex_least_squares(p[:, j][:, kept], y[:, j])
    fitted = np.einsum("rjc,jc->rj", p, weights)
    used = weights.max(axis=0) > 0
    return StackModel([m if u else None for m, u in zip(models, used, strict=True)], names,
                      weights.tolist(), [float(v) for v in nmse_per_joint(fitted, y)],
                      time.perf_counter() - started)
