"""Property-based tests of the readers: whatever bytes a file holds, a reader gives its
result or a one-line PenndynError, never another exception; a journal never loses a
record it can read."""

from __future__ import annotations

import io
import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from penndyn._io import append_json_line, read_json_lines
from penndyn.data import Dataset, read_csv
from penndyn.errors import PenndynError
from penndyn.models import ModelConfig
from penndyn.train import _folder

FAST = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
JSON = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(),
                    lambda inner: st.lists(inner, max_size=4)
                    | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)


def _file(data: bytes, suffix: str) -> Path:
    path = Path(tempfile.mkdtemp()) / f"f{suffix}"
    path.write_bytes(data)
    return path


def _one_line(exc: PenndynError) -> None:
    assert "\n" not in str(exc).strip()


def _refused(call, *args, **kwargs) -> None:
    """``call`` must raise a one-line PenndynError."""
    with pytest.raises(PenndynError) as info:
        call(*args, **kwargs)
    _one_line(info.value)


@FAST
@given(st.lists(st.binary(max_size=40) | JSON.map(lambda v: json.dumps(v).encode()),
                max_size=8),
       st.dictionaries(st.text(max_size=5), st.integers(), min_size=1, max_size=3))
def test_a_journal_keeps_every_readable_record_and_the_next_one(lines, record):
    path = _file(b"\n".join(lines), ".jsonl")
    before, _ = read_json_lines(path)
    assert all(isinstance(r, dict) for r in before)
    append_json_line(path, record)
    after, _ = read_json_lines(path)
    assert after[: len(before)] == before and after[-1] == record


@FAST
@given(st.dictionaries(st.sampled_from(
    ["kind", "dof", "hidden", "gravity_hidden", "friction_hidden", "friction_head",
     "activation", "alpha", "joint_scale", "q_mean", "q_std", "qd_std", "mass_input_std",
     "diagonal_epsilon", "other"]), JSON, max_size=6))
def test_a_model_configuration_is_built_or_refused_in_one_line(d):
    try:
        config = ModelConfig.from_dict({"kind": "penn", "dof": 3, **d})
    except PenndynError as exc:
        _one_line(exc)
        return
    assert config.dof >= 1 and config.kind in ("lnn", "penn", "tspenn")


@FAST
@given(st.binary(max_size=300))
def test_any_bytes_as_a_data_set_are_refused_in_one_line(data):
    _refused(Dataset.load, _file(data, ".npz"))


@FAST
@given(st.dictionaries(st.sampled_from(["t", "q", "qd", "qdd", "tau_m", "trajectory",
                                        "metadata"]),
                       st.lists(st.floats(allow_nan=True), max_size=6), min_size=1))
def test_an_npz_of_odd_arrays_loads_or_is_refused_in_one_line(arrays):
    buffer = io.BytesIO()
    np.savez(buffer, **{k: np.asarray(v) for k, v in arrays.items()})
    try:
        Dataset.load(_file(buffer.getvalue(), ".npz"))
    except PenndynError as exc:
        _one_line(exc)


@FAST
@given(st.binary(max_size=400) | st.text(max_size=400).map(str.encode))
def test_any_csv_is_read_or_refused_in_one_line(data):
    try:
        read_csv(_file(data, ".csv"), dof=2)
    except PenndynError as exc:
        _one_line(exc)


@FAST
@given(st.binary(max_size=200))
def test_any_bytes_as_a_checkpoint_are_refused_in_one_line(data):
    _refused(_folder.read_checkpoint, _file(data, ".safetensors"))
