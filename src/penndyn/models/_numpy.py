"""A float64 numpy snapshot of a model's torque: the low-latency path for control loops.

The same arithmetic as ``LagrangianModel.virtual_torque`` (see that module), with numpy
instead of torch: for one state the per-call overhead of numpy is a fraction of
torch's, which is what a controller calling the model every millisecond pays.
"""

from __future__ import annotations

import numpy as np

from penndyn.models._lagrangian import LagrangianModel


def _layers(net) -> list[tuple[np.ndarray, np.ndarray]]:
    return [
        (layer.weight.detach().double().numpy().copy(), layer.bias.detach().double().numpy().copy())
        for layer in net.layers
    ]


def _softplus(a: np.ndarray) -> np.ndarray:
    return np.logaddexp(0.0, a)


class NumpyTorque:
    """Callable ``(q, qd, qdd) -> tau_m`` (N m) in float64 from a snapshot of ``model``.

    Takes (n,) or (B, n) arrays. Later changes to the model's weights are not seen.
    """

    def __init__(self, model: LagrangianModel):
        c = model.config
        self.dof = c.dof
        self.alpha = float(c.alpha)
        self.shift = float(c.diagonal_shift)
        self.epsilon = float(c.diagonal_epsilon)
        self.tanh = c.activation == "tanh"
        self.mass = _layers(model.mass_net)
        self.gravity = None if model.gravity_net is None else _layers(model.gravity_net)
        self.friction = None if model.friction_net is None else _layers(model.friction_net)
        self.m = model.n_entries
        n = c.dof
        self._rows, self._cols = np.tril_indices(n, -1)
        self._diag = np.arange(n)

    def _act(self, a):
        if self.tanh:
            z = np.tanh(a)
            return z, 1.0 - z * z
        return _softplus(a), 0.5 * (1.0 + np.tanh(0.5 * a))  # sigmoid, overflow-free

    def _mlp(self, layers, x):
        for w, b in layers[:-1]:
            x = self._act(x @ w.T + b)[0]
        w, b = layers[-1]
        return x @ w.T + b

    def __call__(self, q, qd, qdd) -> np.ndarray:
        q, qd, qdd = (np.asarray(v, dtype=np.float64) for v in (q, qd, qdd))
        single = q.ndim == 1
        if single:
            q, qd, qdd = q[None], qd[None], qdd[None]
        n, m, batch = self.dof, self.m, q.shape[0]
        x, dx, slopes = q, qd, []
        for w, b in self.mass[:-1]:
            x, s = self._act(x @ w.T + b)
            dx = s * (dx @ w.T)
            slopes.append(s)
        w, b = self.mass[-1]
        out, dout = x @ w.T + b, dx @ w.T
        raw = out[:, :n] + self.shift
        sd = 0.5 * (1.0 + np.tanh(0.5 * raw))
        L = np.zeros((batch, n, n))
        Ld = np.zeros((batch, n, n))
        L[:, self._diag, self._diag] = _softplus(raw) + self.epsilon
        L[:, self._rows, self._cols] = out[:, n:m]
        Ld[:, self._diag, self._diag] = sd * dout[:, :n]
        Ld[:, self._rows, self._cols] = dout[:, n:m]
        Lt, Ldt = L.transpose(0, 2, 1), Ld.transpose(0, 2, 1)
        v = (Lt @ qd[:, :, None])[:, :, 0]  # L^T qd
        inertia = (L @ (Lt @ qdd[:, :, None]))[:, :, 0]
        h_dot_qd = (Ld @ v[:, :, None] + L @ (Ldt @ qd[:, :, None]))[:, :, 0]
        outer = qd[:, :, None] * v[:, None, :]
        bar = np.empty((batch, m))
        bar[:, :n] = outer[:, self._diag, self._diag] * sd
        bar[:, n:] = outer[:, self._rows, self._cols]
        z = bar @ w[:m]
        for (w, _), s in zip(reversed(self.mass[:-1]), reversed(slopes), strict=True):
            z = (z * s) @ w
        g = out[:, m:] if self.gravity is None else self._mlp(self.gravity, q)
        tau = inertia + h_dot_qd - z + g
        if self.friction is not None:
            tau -= self._mlp(self.friction, qd)
        tau /= self.alpha
        return tau[0] if single else tau
