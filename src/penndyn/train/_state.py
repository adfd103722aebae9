"""What one training run carries from phase to phase (``RunState``) and the best
weights of a phase so far (``Best``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from penndyn._io import append_json_line
from penndyn.models import LagrangianModel, ModelConfig
from penndyn.progress import Progress
from penndyn.train import _folder as folder
from penndyn.train._config import TrainConfig


@dataclass
class RunState:
    """One run: the model being trained and its configuration, how it trains, the
    model folder it writes (None: none), its progress, the log records so far and the
    chain's regressors (computed once, shared by the phases)."""

    model: LagrangianModel
    model_config: ModelConfig
    config: TrainConfig
    out_dir: Path | None
    progress: bool | Progress = False
    log: list[dict[str, Any]] = field(default_factory=list)
    regressors: dict = field(default_factory=dict)

    def record(self, record: dict[str, Any]) -> None:
        """Add a log record, to the model folder's log too."""
        self.log.append(record)
        if self.out_dir is not None:
            append_log(self.out_dir, record)


def append_log(out_dir: Path, record: dict[str, Any]) -> None:
    """One record appended to the model folder's training log."""
    out_dir.mkdir(parents=True, exist_ok=True)
    append_json_line(out_dir / folder.LOG, record)


@dataclass
class Best:
    """The best validation loss so far, its epoch and weights, and the epochs since."""

    loss: float = math.inf
    epoch: int = -1
    bad: int = 0
    weights: dict[str, torch.Tensor] | None = None

    def offer(self, model: LagrangianModel, loss: float, epoch: int) -> bool:
        """Keep the model's weights if ``loss`` is the best yet; whether it was."""
        if loss < self.loss:
            self.loss, self.epoch, self.bad = loss, epoch, 0
            self.weights = {k: v.detach().clone() for k, v in model.state_dict().items()}
            return True
        self.bad += 1
        return False

    @staticmethod
    def of(state: dict[str, Any]) -> Best:
        """The best a checkpoint's state recorded."""
        return Best(state["best_loss"], state["best_epoch"], state["bad"],
                    {k: v.clone() for k, v in state["tensors"]["best"].items()})
