"""The documented defaults are the code's: docs/models.md states the training recipe."""

from __future__ import annotations

from pathlib import Path

from penndyn import train

DOC = (Path(__file__).parents[1] / "docs" / "models.md").read_text()


def test_documented_training_defaults_match_train_config():
    c = train.TrainConfig()
    stated = {
        f"mini-batches of {c.batch_size}": True,
        f"from {c.learning_rate:.0e} to {c.final_learning_rate:.0e}".replace("e-0", "e-"): True,
        f"patience {c.patience} epochs": True,
        f"The default is\n  {c.refine_epochs} epochs": True,
        f"(`refine_learning_rate`, {c.refine_learning_rate:.0e})".replace("e-0", "e-"): True,
        f"|qd| <= {c.speed_tol:.0e} rad/s and |qdd| <= {c.accel_tol:.0e} rad/s^2"
        .replace("e-0", "e-"): True,
        f"at least {c.min_static} of them": True,
        "70/15/15 %": c.split == (0.7, 0.15, 0.15),
    }
    missing = [text for text, holds in stated.items() if not (holds and text in DOC)]
    assert not missing, f"docs/models.md does not state these defaults: {missing}"


def test_documented_alpha_target_matches_the_code():
    assert f"alpha = {train.ALPHA_TARGET_RMS:g} N m / RMS(tau_m)" in DOC
