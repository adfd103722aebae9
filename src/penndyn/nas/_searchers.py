"""Searchers with one interface: ``propose() -> Architecture``, ``observe(arch, reward)``.

``replay(arch, reward)`` rebuilds a searcher's state from a journal on resume: the
controller's state is a deterministic function of its seed and the observed trials.

No searcher proposes an architecture twice while the space has one it has not proposed:
a repeat costs a trial and teaches nothing. Random search is therefore the paper's
exhaustive random search (uniform over the architectures, without replacement), the
controller samples its policy restricted to untried architectures, and a repeat of
TPE's is dropped and TPE asked again, up to 10 times (TPE takes the best of its
candidates, so a converged TPE can still repeat; such a proposal is a cached trial).
"""

from __future__ import annotations

import json
import math
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from penndyn._seeding import keeps_global_rng
from penndyn.nas._space import Architecture, SearchSpace


@runtime_checkable
class Searcher(Protocol):
    """What the search runner asks of a searcher (random, TPE, the RL controller)."""

    def settings(self) -> dict:
        """What defines it (JSON), compared on resume."""

    def propose(self) -> Architecture:
        """The next architecture to try."""

    def observe(self, arch: Architecture, reward: float) -> None:
        """Learn from a trial's reward."""

    def replay(self, arch: Architecture, reward: float) -> None:
        """Rebuild the state from a journaled trial on resume (as ``observe`` would)."""


@runtime_checkable
class StatefulSearcher(Searcher, Protocol):
    """A searcher whose state is saved between trials (the RL controller), so a resume
    need not replay the journal."""

    def state_tensors(self) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
        """Tensors and string metadata of its state."""

    def load_state_tensors(self, tensors: dict[str, torch.Tensor], meta: dict[str, str]
                           ) -> None:
        """Restore a state written by ``state_tensors`` (raises if it does not fit)."""


# Increased when a searcher's algorithm changes, so that a search journaled by another
# version is not resumed as if it were the same (2: no repeats before exhaustion;
# 3: the controller decides alpha first; 4: it is pulled towards its incumbent).
SEARCHER_VERSION = 4
# The controller's default incumbent weight (benchmarks/nas_tune.py; docs/nas.md).
INCUMBENT_WEIGHT = 30.0


class _Untried:
    """The architectures not proposed yet, as decision codes (-1: a slot not visited), so
    that a searcher can sample without replacement. Once every architecture has been
    proposed, all are open again (a longer run repeats)."""

    def __init__(self, space: SearchSpace):
        self.archs = space.architectures()
        self.index = {a: i for i, a in enumerate(self.archs)}
        n_slots = len(space.slots())
        self.codes = np.full((len(self.archs), n_slots), -1)
        for i, a in enumerate(self.archs):
            code = space.encode(a)
            visited = len(a.hidden) + (len(a.hidden) < n_slots - 1)
            self.codes[i, :visited] = code[:visited]
            self.codes[i, -1] = code[-1]
        self.open = np.ones(len(self.archs), bool)

    def mark(self, arch: Architecture) -> None:
        i = self.index.get(arch)
        if i is not None:
            self.open[i] = False
        if not self.open.any():
            self.open[:] = True

    def allowed(self, prefix: list[tuple[int, int]], slot: int, choices: int) -> np.ndarray:
        """Which choices of ``slot``, after the decisions ``prefix``, still lead to an
        untried architecture."""
        rows = self.open.copy()
        for s, a in prefix:
            rows &= self.codes[:, s] == a
        out = np.zeros(choices, bool)
        out[np.unique(self.codes[rows, slot])] = True
        return out


class RandomSearch:
    """The paper's exhaustive random search: uniform over the architectures, without
    replacement."""

    name = "random"

    def __init__(self, space: SearchSpace, seed: int = 0):
        self.space = space
        self.rng = np.random.default_rng(seed)
        self.untried = _Untried(space)

    def settings(self) -> dict:
        """What defines the searcher's behaviour (a resumed search must match it)."""
        return {"name": self.name, "version": SEARCHER_VERSION}

    def propose(self) -> Architecture:
        arch = self.untried.archs[int(self.rng.choice(np.flatnonzero(self.untried.open)))]
        self.untried.mark(arch)
        return arch

    def observe(self, arch: Architecture, reward: float) -> None:
        pass

    def replay(self, arch: Architecture, reward: float) -> None:
        self.propose()


class RLController(nn.Module):
    """The paper's controller: one LSTM cell, a learned start token, an embedding and a
    softmax head per decision, REINFORCE (eqs. 13-14) with a moving-average baseline and
    an entropy bonus. Layer decisions stop at the first 0; alpha is always decided.

    With ``alpha_first`` (the default) alpha is the first decision, taken from the start
    token alone, and the widths follow given alpha: alpha matters most (a wrong one
    costs tens of percent of error, whatever the widths) and so is learned as a single
    softmax instead of through every width context. ``alpha_first=False`` decides it
    after the widths (penndyn before searcher version 3); on the shipped tables that
    needs more trials (docs/nas.md).

    The advantage is the reward minus the moving-average baseline (taken before this
    reward updates it); with ``normalize`` it is also divided by a moving standard
    deviation of the rewards, so that the step size does not depend on the reward's
    scale (eq. 15's rewards span hundreds).

    ``incumbent_weight`` adds ``-weight * log p(widths of the best architecture so far
    | its alpha)`` to each step's loss (priority-queue training, Abolafia et al. 2018,
    with a queue of one): the width decisions are pulled towards the incumbent's, and
    since the controller samples only untried architectures, it proposes the
    incumbent's untried neighbours more often. Alpha is left to REINFORCE alone: pulled
    towards the incumbent's alpha too, the controller commits to the first good alpha it
    meets, and about half the runs stay there for tens of trials when a second alpha is
    nearly as good (docs/nas.md). 0 gives plain REINFORCE."""

    name = "rl"

    @keeps_global_rng
    def __init__(self, space: SearchSpace, seed: int = 0, units: int = 32,
                 learning_rate: float = 0.05, baseline_decay: float = 0.8,
                 entropy_weight: float = 0.03, reward_scale: float = 0.01,
                 normalize: bool = False, alpha_first: bool = True,
                 incumbent_weight: float = INCUMBENT_WEIGHT):
        super().__init__()
        self.space = space
        self.slots = space.slots()
        self.generator = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        self.cell = nn.LSTMCell(units, units)
        self.start = nn.Parameter(torch.zeros(1, units))
        self.embeddings = nn.ModuleList(nn.Embedding(len(c), units) for _, c in self.slots)
        self.heads = nn.ModuleList(nn.Linear(units, len(c)) for _, c in self.slots)
        self.optimizer = torch.optim.Adam(self.parameters(), lr=learning_rate)
        self.baseline: float | None = None
        self.variance = 0.0
        self.normalize = normalize
        self.alpha_first = alpha_first
        self.decay, self.entropy_weight, self.scale = baseline_decay, entropy_weight, reward_scale
        self.hyper = {"units": units, "learning_rate": learning_rate,
                      "baseline_decay": baseline_decay, "entropy_weight": entropy_weight,
                      "reward_scale": reward_scale, "normalize": normalize,
                      "alpha_first": alpha_first, "incumbent_weight": incumbent_weight}
        self.incumbent_weight = incumbent_weight
        self.incumbent: tuple[float, list[int]] | None = None  # (scaled reward, decisions)
        self.steps = 0
        self.untried = _Untried(space)

    def _order(self) -> list[int]:
        """The slots in the order the controller decides them (alpha first by default)."""
        n_layers = len(self.slots) - 1
        layers = list(range(n_layers))
        return [n_layers, *layers] if self.alpha_first else [*layers, n_layers]

    def _run(self, decisions: list[int] | None = None, widths_only: bool = False):
        """One pass of the controller: samples an architecture among the untried ones
        (``decisions`` None) or scores ``decisions``. Returns the decision indices, their
        log-probability under the policy (``widths_only``: of the width decisions alone,
        given alpha), and the policy's entropy."""
        units = self.start.shape[1]
        h = c = torch.zeros(1, units)
        x = self.start
        chosen, logp, entropy = [], torch.zeros(()), torch.zeros(())
        alpha_slot = len(self.slots) - 1
        layers_done = False
        for slot in self._order():
            if slot != alpha_slot and layers_done:
                continue
            h, c = self.cell(x, (h, c))
            logits = self.heads[slot](h)[0]
            dist = torch.distributions.Categorical(logits=logits)
            if decisions is None:
                allowed = torch.from_numpy(self.untried.allowed(chosen, slot, len(logits)))
                probs = torch.softmax(logits.masked_fill(~allowed, -math.inf), 0)
                a = int(torch.multinomial(probs, 1, generator=self.generator))
            else:
                a = decisions[slot]
            if not (widths_only and slot == alpha_slot):
                logp = logp + dist.log_prob(torch.tensor(a))
            entropy = entropy + dist.entropy()
            chosen.append((slot, a))
            x = self.embeddings[slot](torch.tensor([a]))
            if slot != alpha_slot and self.slots[slot][1][a] == 0:
                layers_done = True  # a width of 0 ends the network
        indices = [0] * len(self.slots)
        for slot, a in chosen:
            indices[slot] = a
        return indices, logp, entropy

    def log_probability(self, decisions: list[int], widths_only: bool = False
                        ) -> torch.Tensor:
        """log p of the decision indices ``decisions`` (``SearchSpace.encode``) under the
        policy; ``widths_only``: of the width decisions alone, given alpha."""
        return self._run(list(decisions), widths_only)[1]

    def sample_indices(self) -> list[int]:
        """The decision indices of one sample of the policy (among untried ones)."""
        with torch.no_grad():
            return self._run()[0]

    def settings(self) -> dict:
        """What defines the controller's behaviour (a resumed search must match it)."""
        return {"name": self.name, "version": SEARCHER_VERSION, **self.hyper}

    def propose(self) -> Architecture:
        with torch.no_grad():
            indices, _, _ = self._run()
        arch = self.space.decode(indices)
        self.untried.mark(arch)
        return arch

    def observe(self, arch: Architecture, reward: float) -> None:
        r = float(reward) * self.scale
        if self.baseline is None:
            self.baseline = r
        advantage = r - self.baseline
        if self.normalize:
            square = advantage * advantage
            self.variance = square if self.variance == 0 else (
                self.decay * self.variance + (1 - self.decay) * square)
            advantage /= math.sqrt(self.variance) + 1e-12
        self.baseline = self.decay * self.baseline + (1 - self.decay) * r
        code = self.space.encode(arch)
        if self.incumbent is None or r > self.incumbent[0]:
            self.incumbent = (r, code)
        _, logp, entropy = self._run(code)
        loss = -advantage * logp - self.entropy_weight * entropy
        if self.incumbent_weight:
            loss = loss - self.incumbent_weight * self._run(self.incumbent[1], True)[1]
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.steps += 1

    def replay(self, arch: Architecture, reward: float) -> None:
        self.propose()
        self.observe(arch, reward)

    # -- the controller's state, for the search journal --------------------------------
    def state_tensors(self) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
        """Weights, Adam moments, sampling generator (tensors) and scalars (metadata)."""
        tensors = {f"param.{k}": v.detach().clone() for k, v in self.state_dict().items()}
        opt = self.optimizer.state_dict()
        for index, state in opt["state"].items():
            for key in ("exp_avg", "exp_avg_sq", "step"):
                tensors[f"adam.{index}.{key}"] = torch.as_tensor(state[key]).clone()
        tensors["generator"] = self.generator.get_state()
        tensors["untried"] = torch.from_numpy(self.untried.open.astype(np.uint8))
        baseline = None if self.baseline is None else float(self.baseline)
        meta = {"baseline": repr(baseline), "variance": repr(float(self.variance)),
                "steps": str(self.steps), "incumbent": json.dumps(self.incumbent)}
        return tensors, meta

    def load_state_tensors(self, tensors: dict[str, torch.Tensor], meta: dict[str, str]
                           ) -> None:
        self.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("param.")})
        opt = self.optimizer.state_dict()
        for index in range(len(opt["param_groups"][0]["params"])):
            if f"adam.{index}.exp_avg" in tensors:
                opt["state"][index] = {key: tensors[f"adam.{index}.{key}"]
                                       for key in ("exp_avg", "exp_avg_sq", "step")}
        self.optimizer.load_state_dict(opt)
        self.generator.set_state(tensors["generator"])
        if "untried" in tensors:
            self.untried.open = tensors["untried"].numpy().astype(bool)
        baseline = meta["baseline"]
        self.baseline = None if baseline == "None" else float(baseline)
        self.variance, self.steps = float(meta["variance"]), int(meta["steps"])
        incumbent = json.loads(meta.get("incumbent", "null"))
        self.incumbent = None if incumbent is None else (incumbent[0], list(incumbent[1]))


class TPESearch:
    """Optuna's TPE through its ask/tell interface (a strong off-the-shelf search)."""

    name = "tpe"

    def __init__(self, space: SearchSpace, seed: int = 0):
        import optuna  # noqa: PLC0415

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        self._optuna = optuna
        self.space = space
        self.study = optuna.create_study(
            direction="maximize", sampler=optuna.samplers.TPESampler(seed=seed))
        self.pending: dict[Architecture, list] = {}
        self.known: dict[Architecture, float] = {}
        self.size = len(space.architectures())
        self.redraws = 10

    def _params(self, trial) -> Architecture:
        slots = self.space.slots()
        hidden = []
        for i, (name, choices) in enumerate(slots[:-1]):
            w = trial.suggest_categorical(name, list(choices))
            if w == 0:
                break
            hidden.append(w)
            if i == len(slots) - 2:
                break
        return Architecture(tuple(hidden), float(trial.suggest_categorical(
            "alpha", list(slots[-1][1]))))

    def settings(self) -> dict:
        """What defines the searcher's behaviour (a resumed search must match it)."""
        return {"name": self.name, "version": SEARCHER_VERSION, "redraws": self.redraws,
                "optuna": self._optuna.__version__}

    def propose(self) -> Architecture:
        for attempt in range(self.redraws):
            trial = self.study.ask()
            arch = self._params(trial)
            if (arch not in self.known or len(self.known) >= self.size
                    or attempt == self.redraws - 1):
                break
            # a repeat: dropped (TPE ignores failed trials), and asked again
            self.study.tell(trial, state=self._optuna.trial.TrialState.FAIL)
        self.pending.setdefault(arch, []).append(trial)
        return arch

    def observe(self, arch: Architecture, reward: float) -> None:
        self.known[arch] = reward
        waiting = self.pending.get(arch)
        if waiting:
            self.study.tell(waiting.pop(0), reward)
        else:
            self.replay(arch, reward)

    def replay(self, arch: Architecture, reward: float) -> None:
        self.known[arch] = reward
        slots = self.space.slots()
        params, dists = {}, {}
        widths = list(arch.hidden) + ([0] if len(arch.hidden) < len(slots) - 1 else [])
        for (name, choices), w in zip(slots[:-1], widths, strict=False):
            params[name] = w
            dists[name] = self._optuna.distributions.CategoricalDistribution(list(choices))
        params["alpha"] = arch.alpha
        dists["alpha"] = self._optuna.distributions.CategoricalDistribution(list(slots[-1][1]))
        self.study.add_trial(self._optuna.trial.create_trial(params=params, distributions=dists,
                                                             value=reward))


METHODS = {"rl": RLController, "rl-no-latency": RLController, "random": RandomSearch,
           "tpe": TPESearch}


def make_searcher(method: str, space: SearchSpace, seed: int = 0):
    if method not in METHODS:
        from penndyn.nas._space import SearchError  # noqa: PLC0415

        raise SearchError(f"unknown search method {method!r}; use one of {sorted(METHODS)}")
    return METHODS[method](space, seed=seed)
