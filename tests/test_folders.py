"""Nothing lost: output folders penndyn did not write are never changed; replacements
happen by rename after the work succeeded; one writer per folder; one-line errors."""

from __future__ import annotations

import json
import os

import pytest

from penndyn import _folders
from penndyn.cli import main
from penndyn.models import ModelConfig
from penndyn.train import TrainConfig, load_model, train

TINY = TrainConfig(epochs=2, static_epochs=2, refine_epochs=1, min_static=1,
                   checkpoint_every=1)


def snapshot(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture()
def data(friction_data):
    return friction_data.segment(2.0)


def test_train_never_changes_a_folder_it_did_not_write(tmp_path, data):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "config.json").write_text('{"mine": true}')
    (user / "notes.txt").write_text("keep me")
    before = snapshot(user)
    for force in (False, True):
        with pytest.raises(_folders.FolderError, match="did not write it"):
            train(data, ModelConfig("penn", 3, (8,)), TINY, out=user, force=force)
        assert snapshot(user) == before
    capsys_status = main(["train", str(tmp_path / "none.npz"), "--model", "penn",
                          "--out", str(user)])
    assert capsys_status == 2 and snapshot(user) == before


def test_force_replaces_only_after_success_and_only_penndyns_files(tmp_path, data, capsys):
    out = tmp_path / "model"
    first = train(data, ModelConfig("penn", 3, (8,)), TINY, out=out)
    manifest = json.loads((out / _folders.MANIFEST).read_text())
    assert manifest["kind"] == "model" and manifest["status"] == "complete"
    assert set(manifest["files"]) == {"config.json", "weights.safetensors", "metrics.json",
                                      "train_log.jsonl"}
    before = snapshot(out)
    # refused without --force, and a bad input with --force changes nothing either
    with pytest.raises(Exception, match="already holds a trained model"):
        train(data, ModelConfig("penn", 3, (8,)), TINY, out=out)
    data.save(tmp_path / "d.npz")
    for bad in (["--alpha", "abc"], ["--model", "tspenn", "--speed-tol", "0"]):
        argv = ["train", str(tmp_path / "d.npz"), "--model", "penn", "--hidden", "8",
                "--epochs", "1", "--out", str(out), "--force", *bad]
        assert main(argv) == 2
        assert snapshot(out) == before
    capsys.readouterr()
    # with force the new model replaces the old one, and nothing is left beside it
    second = train(data, ModelConfig("penn", 3, (8,)), TINY, out=out, force=True)
    assert second.folder == out
    assert not _folders.staging_path(out).exists()
    assert snapshot(out) != before and load_model(out) is not None
    del first
    # a file the user put in a penndyn folder stops the replacement
    (out / "my-plot.png").write_bytes(b"x")
    with pytest.raises(_folders.FolderError, match="my-plot.png"):
        train(data, ModelConfig("penn", 3, (8,)), TINY, out=out, force=True)
    assert (out / "my-plot.png").read_bytes() == b"x"


def test_weights_are_checked_against_the_manifest(tmp_path, data):
    out = tmp_path / "model"
    train(data, ModelConfig("penn", 3, (8,)), TINY, out=out)
    raw = bytearray((out / "weights.safetensors").read_bytes())
    raw[-1] ^= 1
    (out / "weights.safetensors").write_bytes(bytes(raw))
    with pytest.raises(Exception, match="not the file penndyn wrote"):
        load_model(out)


def test_one_writer_per_folder(tmp_path, data):
    out = tmp_path / "model"
    with _folders.lock(out):
        with pytest.raises(_folders.FolderError, match=f"penndyn process {os.getpid()}"):
            train(data, ModelConfig("penn", 3, (8,)), TINY, out=out)
    assert not out.exists()


@pytest.mark.slow  # over 10 s on 2 idle cores
def test_run_refuses_a_foreign_folder_and_needs_force_for_its_own(tmp_path, capsys):
    user = tmp_path / "report"
    user.mkdir()
    (user / "data.npz").write_bytes(b"the user's")
    argv = ["run", "--seconds", "4", "--trajectories", "4", "--rate", "50", "--epochs", "2",
            "--eval-seconds", "3", "--out", str(user)]
    assert main(argv) == 2
    assert "did not write it" in capsys.readouterr().err
    assert (user / "data.npz").read_bytes() == b"the user's"
    out = tmp_path / "run"
    argv[-1] = str(out)
    assert main(argv) == 0
    assert json.loads((out / _folders.MANIFEST).read_text())["kind"] == "run"
    capsys.readouterr()
    assert main(argv) == 2 and "--force" in capsys.readouterr().err
    assert main([*argv, "--force"]) == 0
    assert not _folders.staging_path(out).exists() and (out / "report.md").exists()


def test_environment_errors_are_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    status = main(["simulate", "--robot", "robot-a", "--seconds", "1", "--rate", "20",
                   "--out", str(blocker / "sub" / "d.npz")])
    err = capsys.readouterr().err.strip()
    assert status == 1 and err.startswith("penndyn: cannot use") and len(err.splitlines()) == 1
    assert "a part of this path is a file, not a folder" in err, err
    # a folder to be made where a file stands: said so (was "File exists")
    status = main(["simulate", "--robot", "robot-a", "--seconds", "1", "--rate", "20",
                   "--out", str(blocker / "d.npz")])
    err = capsys.readouterr().err.strip()
    assert status == 1 and len(err.splitlines()) == 1, err


def test_a_full_disk_names_the_file(tmp_path, capsys, monkeypatch):
    """A full disk's write raises ENOSPC without a file name; the line names the file
    (was "penndyn: cannot use: No space left on device"), and nothing is left behind."""
    import errno

    from penndyn import _io

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(_io.os, "fsync", full)
    out = tmp_path / "d.npz"
    status = main(["simulate", "--robot", "robot-a", "--seconds", "1", "--rate", "20",
                   "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert status == 1 and err == f"penndyn: cannot use {out}: No space left on device", err
    assert list(tmp_path.iterdir()) == []


def test_journal_skips_bad_lines_anywhere_and_is_only_appended(tmp_path):
    from penndyn._io import append_json_line, read_json_lines
    from penndyn.nas._run import read_journal_file

    journal = tmp_path / "journal.jsonl"
    for i in range(3):
        append_json_line(journal, {"trial": i})
    lines = journal.read_bytes().split(b"\n")
    lines[1] = b'{"trial": 1, "torn'  # damage in the middle
    journal.write_bytes(b"\n".join(lines)[:-1])  # and a last line without its newline
    records, bad = read_json_lines(journal)
    assert [r["trial"] for r in records] == [0, 2] and bad == [2]
    before = journal.read_bytes()
    append_json_line(journal, {"trial": 3})
    assert journal.read_bytes().startswith(before)  # appended, never rewritten
    with pytest.warns(RuntimeWarning, match="skipped 1 unreadable line"):
        assert [r["trial"] for r in read_journal_file(journal)] == [0, 2, 3]


def test_nan_gains_are_refused_not_integrated_forever(capsys, tmp_path):
    for flag in ("--kp", "--kd", "--rtol"):
        status = main(["simulate", "--robot", "robot-a", "--seconds", "1", flag, "nan",
                       "--out", str(tmp_path / "d.npz")])
        err = capsys.readouterr().err
        assert status == 2 and "finite" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "d.npz").exists()


def test_replacing_never_removes_a_neighbour_and_export_follows_the_rules(tmp_path, data):
    out = tmp_path / "model"
    train(data, ModelConfig("penn", 3, (8,)), TINY, out=out)
    neighbour = tmp_path / ".model.old"  # a name the replacement might have used
    neighbour.mkdir()
    (neighbour / "keep.txt").write_text("mine")
    train(data, ModelConfig("penn", 3, (8,)), TINY, out=out, force=True)
    assert (neighbour / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".model.lock", ".model.old", "model"]

    from penndyn.embedded import export

    model = load_model(out)
    user = tmp_path / "c"
    user.mkdir()
    (user / "main.c").write_text("int main(void) { return 0; }")
    with pytest.raises(_folders.FolderError, match="did not write it"):
        export(model, "host", user, force=True)
    assert sorted(p.name for p in user.iterdir()) == ["main.c"]
    ours = tmp_path / "c2"
    export(model, "host", ours)
    assert json.loads((ours / _folders.MANIFEST).read_text())["kind"] == "export"
    with pytest.raises(Exception, match="exists; use --force"):
        export(model, "host", ours)
    export(model, "host", ours, force=True)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".c2.old")]
    # a listed file the user edited since stops --force, naming the file (was: replaced)
    edited = ours / "penndyn_model.c"
    edited.write_text(edited.read_text() + "/* the user's tuning */\n")
    before = snapshot(ours)
    with pytest.raises(_folders.FolderError, match="penndyn_model.c changed since"):
        export(model, "host", ours, force=True)
    assert snapshot(ours) == before
    # the same for a model folder whose config the user edited
    config = out / "config.json"
    config.write_text(config.read_text().replace("{", "{ ", 1))
    with pytest.raises(_folders.FolderError, match="config.json changed since"):
        train(data, ModelConfig("penn", 3, (8,)), TINY, out=out, force=True)


def test_search_refuses_a_folder_it_did_not_write(tmp_path, data, capsys):
    data.save(tmp_path / "d.npz")
    user = tmp_path / "s"
    user.mkdir()
    (user / "best").mkdir()
    (user / "best" / "thesis.tex").write_text("mine")
    status = main(["search", str(tmp_path / "d.npz"), "--target", "stm32f4", "--trials", "1",
                   "--out", str(user)])
    err = capsys.readouterr().err
    assert status == 2 and "did not write it" in err
    assert (user / "best" / "thesis.tex").read_text() == "mine"


def test_one_writing_sequence_for_every_output_folder(tmp_path):
    """``_folders.writing``: built beside and renamed in; the user's empty folder filled,
    not replaced; finished work replaced only with force, after the block succeeded;
    a failure leaves no trace of a job that starts over, and keeps a checkpointing
    job's work for resume, which continues it where it is."""
    out = tmp_path / "out"
    out.mkdir()
    inode = out.stat().st_ino
    with _folders.writing(out, "run") as w:
        assert w.path != out and w.replaces  # built beside, even for a new folder
        (w.path / "a.txt").write_text("1")
        w.settings = {"n": 1}
    assert out.stat().st_ino == inode  # the user's empty folder: filled in place
    manifest = json.loads((out / _folders.MANIFEST).read_text())
    assert manifest["status"] == "complete" and manifest["settings"] == {"n": 1}
    assert set(manifest["files"]) == {"a.txt"}
    with pytest.raises(_folders.FolderError, match="--force"):
        with _folders.writing(out, "run"):
            pytest.fail("finished work entered without force")
    with pytest.raises(RuntimeError):
        with _folders.writing(out, "run", force=True) as w:
            (w.path / "a.txt").write_text("2")
            raise RuntimeError("the work failed")
    assert (out / "a.txt").read_text() == "1"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".out.lock", "out"]
    with _folders.writing(out, "run", force=True) as w:
        (w.path / "a.txt").write_text("3")
    assert (out / "a.txt").read_text() == "3"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".out.lock", "out"]
    with pytest.raises(_folders.FolderError, match="holds a penndyn run"):
        with _folders.writing(out, "model", force=True):
            pytest.fail("another kind entered")

    job = tmp_path / "job"
    with pytest.raises(KeyboardInterrupt):
        with _folders.writing(job, "model", resumable=True) as w:
            assert w.path == job and not w.resumed  # new: written in place
            w.path.mkdir()
            _folders.write_manifest(w.path, "model", status="running")
            (w.path / "checkpoint").write_text("half")
            raise KeyboardInterrupt
    assert (job / "checkpoint").read_text() == "half"  # kept for resume
    with _folders.writing(job, "model", resumable=True, resume=True) as w:
        assert w.path == job and w.resumed
        (w.path / "checkpoint").unlink()
        (w.path / "weights").write_text("done")
    with pytest.raises(KeyboardInterrupt):  # a forced replacement, stopped
        with _folders.writing(job, "model", resumable=True, force=True) as w:
            assert w.replaces
            (w.path / "weights").write_text("new, half")
            raise KeyboardInterrupt
    assert (job / "weights").read_text() == "done"
    with _folders.writing(job, "model", resumable=True, resume=True) as w:
        assert w.replaces and w.resumed and (w.path / "weights").read_text() == "new, half"
        (w.path / "weights").write_text("new")
    assert (job / "weights").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".job.lock", ".out.lock", "job",
                                                          "out"]


def test_recover_finishes_or_drops_what_a_kill_left_of_a_swap(tmp_path):
    dest = tmp_path / "best"
    staged = _folders.staging_path(dest)
    staged.mkdir()
    _folders.write_manifest(staged, "model")
    _folders.recover(dest, "model", whole=True)  # cut between the renames: finished
    assert dest.is_dir() and not staged.exists()
    staged.mkdir()
    (staged / "half").write_text("x")
    old = tmp_path / ".best.old-abc"
    old.mkdir()
    mine = tmp_path / ".best.old-mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("not penndyn's")
    _folders.recover(dest, "model", whole=False)  # a copy cut short: dropped
    assert not staged.exists() and not old.exists() and dest.is_dir()
    assert (mine / "notes.txt").read_text() == "not penndyn's"


def test_no_writer_names_the_hidden_siblings_of_a_folder():
    """The lock, staging and old-folder names are ``_folders``'s alone (a writer that
    named them would break when they change)."""
    from pathlib import Path

    import penndyn

    package = Path(penndyn.__file__).parent
    offenders = [f"{path.relative_to(package)}: {name}"
                 for path in sorted(package.rglob("*.py")) if path.name != "_folders.py"
                 for name in ('.lock"', ".partial", ".old-", 'lock").unlink')
                 if name in path.read_text(encoding="utf-8")]
    assert offenders == []
