"""The Lagrangian torque against a float64 autograd reference; H positive definite."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from penndyn.models import (
    LNN,
    PENN,
    TSPENN,
    ModelConfig,
    ModelConfigError,
    NumpyTorque,
    build,
    predict,
)

MAKERS = {"lnn": LNN, "penn": PENN, "tspenn": TSPENN}


def scaling(dof):
    """Per-joint scaling spanning 1000x and input normalization (what alpha="auto" picks)."""
    k = np.geomspace(0.03, 30.0, dof) if dof > 1 else np.array([4.0])
    return dict(joint_scale=tuple(k), q_mean=tuple(np.linspace(-0.3, 0.5, dof)),
                q_std=tuple(np.linspace(0.4, 2.0, dof)), qd_std=tuple(np.linspace(2.0, 0.5, dof)),
                mass_input_std=0.7)


def autograd_torque(model, q, qd, qdd):
    """tau = H qdd + dH/dt qd - 1/2 d/dq (qd^T H qd) + g - f with dH/dq by autograd."""
    out = []
    for b in range(q.shape[0]):
        qb = q[b : b + 1]
        jac = torch.autograd.functional.jacobian(lambda x: model.mass_matrix(x)[0], qb)
        dH = jac[:, :, 0, :]  # dH_ij / dq_k
        H = model.mass_matrix(qb)[0]
        h_dot = (dH * qd[b]).sum(-1)
        d_kinetic = 0.5 * torch.einsum("ijk,i,j->k", dH, qd[b], qd[b])
        c = h_dot @ qd[b] - d_kinetic
        out.append(H @ qdd[b] + c + model.gravity(qb)[0] - model.friction(qd[b : b + 1])[0])
    return torch.stack(out)


@pytest.mark.parametrize("kind", list(MAKERS))
@pytest.mark.parametrize("dof", [1, 3, 7])
@pytest.mark.parametrize("activation", ["tanh", "softplus"])
@pytest.mark.parametrize("scaled", [False, True], ids=["alpha", "per-joint"])
def test_torque_matches_float64_autograd(kind, dof, activation, scaled):
    torch.manual_seed(dof)
    extra = scaling(dof) if scaled else {}
    model = MAKERS[kind](dof, hidden=(32, 32), alpha=7.0, activation=activation,
                         **extra).double()
    gen = torch.Generator().manual_seed(1)
    q, qd, qdd = (torch.randn(12, dof, generator=gen, dtype=torch.float64) for _ in range(3))
    fast = model.torque(q, qd, qdd)
    ref = autograd_torque(model, q, qd, qdd) / 1.0
    rel = ((fast - ref).abs().max() / ref.abs().max()).item()
    # k spanning 1000x scales joints' terms by up to 1e6 against each other: float64
    # round-off (1e-16) then shows at ~1e-10 of the largest torque
    assert rel < (1e-9 if scaled else 1e-10)
    lat = model.latents(q, qd, qdd)
    total = lat["inertia"] + lat["coriolis"] + lat["gravity"] - lat["friction"]
    assert torch.allclose(total, fast, rtol=1e-12, atol=1e-14)
    H = model.mass_matrix(q)
    assert torch.allclose(lat["inertia"], (H @ qdd.unsqueeze(2)).squeeze(2), rtol=1e-10)


def test_coriolis_is_zero_at_rest_and_quadratic_in_speed():
    model = TSPENN(3).double()
    q = torch.randn(5, 3, dtype=torch.float64)
    qd = torch.randn(5, 3, dtype=torch.float64)
    zero = torch.zeros_like(q)
    c1 = model.latents(q, qd, zero)["coriolis"]
    c2 = model.latents(q, 2 * qd, zero)["coriolis"]
    assert torch.allclose(c2, 4 * c1, rtol=1e-10, atol=1e-14)
    assert torch.all(model.latents(q, zero, zero)["coriolis"] == 0)


def test_mass_matrix_positive_definite_even_for_large_weights():
    model = LNN(7, hidden=(16,)).double()
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(3.0)
    q = torch.randn(200, 7, dtype=torch.float64) * 3
    H = model.mass_matrix(q)
    assert torch.allclose(H, H.transpose(1, 2))
    assert torch.linalg.eigvalsh(H)[:, 0].min() > 0
    L, _ = model.mass.cholesky(model.mass_net(q)[:, : model.n_entries])
    assert torch.diagonal(L, dim1=1, dim2=2).min() >= model.config.diagonal_epsilon


def test_alpha_scales_outputs_only():
    torch.manual_seed(0)
    a = PENN(3, alpha=1.0).double()
    b = build(a.config.with_alpha(100.0)).double()
    b.load_state_dict(a.state_dict())
    x = [torch.randn(4, 3, dtype=torch.float64) for _ in range(3)]
    assert torch.allclose(b.torque(*x) * 100, a.torque(*x), rtol=1e-12)
    assert torch.allclose(b.mass_matrix(x[0]) * 100, a.mass_matrix(x[0]), rtol=1e-12)


@pytest.mark.parametrize("kind", list(MAKERS))
@pytest.mark.parametrize("scaled", [False, True], ids=["alpha", "per-joint"])
def test_numpy_snapshot_matches_torch(kind, scaled):
    torch.manual_seed(3)
    model = MAKERS[kind](3, alpha=40.0, **(scaling(3) if scaled else {}))
    fast = NumpyTorque(model)
    rng = np.random.default_rng(0)
    x = [rng.normal(size=(9, 3)) for _ in range(3)]
    ref = model.double().torque(*(torch.tensor(v) for v in x)).detach().numpy()
    assert np.max(np.abs(fast(*x) - ref)) / np.abs(ref).max() < 1e-12
    assert np.allclose(fast(x[0][0], x[1][0], x[2][0]), ref[0], rtol=1e-12)


def test_per_joint_scale_is_a_change_of_coordinates():
    """With k, the model is the unscaled one in coordinates q' = q / k: tau = tau' / (alpha k),
    H = H' / (alpha k k^T), g = g' / (alpha k), f = f' / (alpha k)."""
    torch.manual_seed(5)
    k = torch.tensor([0.25, 1.5, 8.0], dtype=torch.float64)  # exact in float32
    # the friction network (the structured head works on the real speed, in rad/s: its
    # scaling is checked in test_friction.py)
    scaled = TSPENN(3, hidden=(16,), friction_hidden=(8, 8), alpha=3.0,
                    joint_scale=tuple(k.tolist())).double()
    plain = TSPENN(3, hidden=(16,), friction_hidden=(8, 8), alpha=1.0).double()
    plain.load_state_dict(scaled.state_dict())
    x = [torch.randn(6, 3, dtype=torch.float64) for _ in range(3)]
    v = [t / k for t in x]
    assert torch.allclose(scaled.torque(*x), plain.torque(*v) / (3.0 * k), rtol=1e-12)
    assert torch.allclose(scaled.mass_matrix(x[0]),
                          plain.mass_matrix(v[0]) / (3.0 * k[:, None] * k[None, :]), rtol=1e-12)
    assert torch.allclose(scaled.gravity(x[0]), plain.gravity(v[0]) / (3.0 * k), rtol=1e-12)
    assert torch.allclose(scaled.friction(x[1]), plain.friction(v[1]) / (3.0 * k), rtol=1e-12)


def test_per_joint_config_is_checked():
    with pytest.raises(ModelConfigError, match="one value per joint"):
        ModelConfig("penn", 3, joint_scale=(1.0, 2.0))
    with pytest.raises(ModelConfigError, match="> 0"):
        ModelConfig("penn", 2, joint_scale=(1.0, -2.0))
    with pytest.raises(ModelConfigError, match="finite"):
        ModelConfig("penn", 2, qd_std=(1.0, float("nan")))
    with pytest.raises(ModelConfigError, match="go together"):
        ModelConfig("penn", 2, q_mean=(0.0, 0.0))
    with pytest.raises(ModelConfigError, match="list of numbers"):
        ModelConfig("penn", 2, joint_scale="ab")
    c = ModelConfig("tspenn", 2, **scaling(2))
    assert ModelConfig.from_dict(json.loads(c.to_json())) == c


def test_predict_returns_float64_latents():
    model = TSPENN(3)
    out = predict(model, np.zeros((10, 3)), np.ones((10, 3)), np.zeros((10, 3)), batch_size=4)
    assert set(out) == {"inertia", "coriolis", "gravity", "friction", "total"}
    assert out["total"].shape == (10, 3) and out["total"].dtype == np.float64


def test_config_round_trip_and_errors():
    cfg = ModelConfig("tspenn", 5, (64, 64), alpha=400.0)
    assert cfg.gravity_hidden == (32, 32, 32, 32) and cfg.friction_hidden is None
    assert cfg.friction_head == "structured"
    net = ModelConfig("penn", 5, friction_head="network")
    assert net.friction_hidden == (32, 32, 32)
    assert ModelConfig("penn", 5, friction_hidden=(8,)).friction_head == "network"
    import json

    assert ModelConfig.from_dict(json.loads(cfg.to_json())) == cfg
    with pytest.raises(ModelConfigError, match="unknown model kind"):
        ModelConfig("delan", 3)
    with pytest.raises(ModelConfigError, match="alpha"):
        ModelConfig("lnn", 3, alpha=0.0)
    with pytest.raises(ModelConfigError, match="unknown model configuration keys"):
        ModelConfig.from_dict({"kind": "lnn", "dof": 3, "colour": "red"})
    with pytest.raises(ModelConfigError, match="friction"):
        ModelConfig("lnn", 3, friction_hidden=(8,))
