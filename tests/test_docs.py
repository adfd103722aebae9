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


README = (Path(__file__).parents[1] / "README.md").read_text()
ARCHITECTURE = (Path(__file__).parents[1] / "docs" / "architecture.md").read_text()


def test_documented_auto_alpha_spreads_match_the_code():
    """README and docs/models.md state the spreads ``alpha="auto"`` goes per joint at
    (they said 100-fold once the code said 10 for TS-PENN)."""
    rule = (f"differ {train.auto_spread('penn'):g}-fold or more (TS-PENN: "
            f"{train.auto_spread('tspenn'):g}-fold")
    assert rule in " ".join(DOC.split()), rule
    assert rule in " ".join(README.split()), rule


def test_documented_checkpoint_is_the_one_file_training_writes():
    from penndyn.train import _folder

    assert f"one file, `{_folder.CHECKPOINT}`" in " ".join(DOC.split())
    assert "checkpoint.json" not in DOC


def test_architecture_names_the_exporters_that_refuse_the_chain():
    """Every caller of ``require_network`` is named as refusing the chain, and the
    chain's float C generator is named as taking it."""
    import re

    source = Path(__file__).parents[1] / "src" / "penndyn"
    callers = {p.relative_to(source).as_posix() for p in source.rglob("*.py")
               if re.search(r"require_network\(model, \"", p.read_text())}
    assert callers == {"models/_numpy.py", "quant/_int8.py"}, callers
    text = " ".join(ARCHITECTURE.split())
    assert ("the numpy torque (`models/_numpy.py`) and int8 quantization "
            "(`quant/_int8.py`) call `require_network`") in text
    assert "_generate_chain_float" in (source / "embedded" / "_codegen.py").read_text()
    assert "(`embedded/_codegen.py`, `_generate_chain_float`) and the ONNX export take " \
        "the chain" in text


def test_the_cli_takes_the_main_jobs_defaults_from_the_library():
    """``penndyn run``'s defaults are ``pipeline.RunSettings``'s (they were retyped)."""
    from penndyn import pipeline
    from penndyn.cli._commands import build_parser

    args = build_parser().parse_args(["run"])
    settings = pipeline.RunSettings()
    for name in ("robot", "seconds", "trajectories", "rate", "epochs", "eval_seconds", "seed"):
        assert getattr(args, name) == getattr(settings, name), name


def test_documented_joint_weighting_matches_the_code():
    from penndyn.train._config import JOINT_WEIGHT_CAP

    flat = " ".join(DOC.split())
    assert f"`{train.TrainConfig.joint_weighting}` (the default)" in flat
    assert f"capped at {JOINT_WEIGHT_CAP:g}" in flat
