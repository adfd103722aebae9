"""Multi-fidelity children: successive halving with ASHA's promotion rule, the calibrated
estimate of a stopped child's full-budget error, resume, and the seed-noise report."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from penndyn.cli import main
from penndyn.nas import (
    Architecture,
    ChildBudget,
    Constraint,
    SearchError,
    SearchSpace,
    _run,
    search,
)
from penndyn.nas._fidelity import Calibration
from penndyn.nas._run import read_journal, read_journal_file

SPACE = SearchSpace(widths=(0, 8, 16, 32), max_layers=2, alphas=(1.0, 10.0))
BUDGET = ChildBudget(steps=90, rungs=3, eta=3)


def base_error(arch: dict) -> float:
    a = Architecture.from_dict(arch)
    return 1.0 + abs(sum(a.hidden) - 24) / 8 + abs(np.log10(a.alpha) - 1)


def budget_child(data_path, arch, dof, friction_hidden, budget, seed, folder):
    """A child whose error falls with its steps by a known factor: the full budget's
    error over a rung's is (1 + 30 / 90) / (1 + 30 / steps), the same for every child."""
    steps = budget.get("steps") or 90  # an epoch budget (no steps): as the full one
    return {"error_percent": base_error(arch) * (1 + 30 / steps), "seconds": 0.0}


def counting_child(data_path, arch, dof, friction_hidden, budget, seed, folder):
    """``budget_child`` that appends its steps to the file $PENNDYN_TEST_COUNT."""
    with open(os.environ["PENNDYN_TEST_COUNT"], "a") as fh:
        fh.write(f"{budget['steps']}\n")
    return budget_child(data_path, arch, dof, friction_hidden, budget, seed, folder)


@pytest.fixture()
def data(search_data):
    return search_data


def test_a_budget_cuts_its_steps_into_rungs_and_rejects_what_cannot_be_cut():
    assert [BUDGET.rung_steps(k) for k in range(3)] == [10, 30, 90]
    assert BUDGET.for_rung(0)["steps"] == 10 and BUDGET.for_rung(2)["rung"] == 2
    old = ChildBudget(epochs=80, batch_size=256, patience=20, learning_rate=3e-3, steps=None,
                      rungs=1)
    # a table built before steps existed records the same settings as then
    assert old.settings() == {"epochs": 80, "batch_size": 256, "learning_rate": 3e-3,
                              "patience": 20}
    for bad in (dict(steps=None, rungs=3), dict(steps=4, rungs=3, eta=3), dict(eta=1),
                dict(rungs=0), dict(steps=0)):
        with pytest.raises(SearchError):
            ChildBudget(**bad)


def test_successive_halving_promotes_the_best_third_and_estimates_the_rest(data, tmp_path):
    c = Constraint("stm32f4", 3, 5e-3)
    r = search(data, tmp_path / "s", constraint=c, space=SPACE, method="random", trials=20,
               child_fn=budget_child, budget=BUDGET)
    journal = read_journal(tmp_path / "s")
    rungs = read_journal_file(tmp_path / "s" / "rungs.jsonl")
    assert len(journal) == 20
    # the rule, checked against the rung journal: promoted exactly when among the best
    # ceil(n / 3) of the n results at that rung so far (the first always)
    for rung in (0, 1):
        seen = []
        lines = [x for x in rungs if x["rung"] == rung]
        assert lines[0]["promoted"]
        for line in lines:
            seen.append(line["error_percent"])
            keep = -(-len(seen) // 3)
            assert line["promoted"] == (line["error_percent"] <= sorted(seen)[keep - 1])
        assert len(lines) == (20 if rung == 0 else sum(x["promoted"] for x in rungs
                                                       if x["rung"] == 0))
    full = [t for t in journal if t["status"] == "ok"]
    stopped = [t for t in journal if t["status"] == "stopped"]
    assert full and stopped and len(full) + len(stopped) == 20
    assert all(t["steps"] == 10 + 30 + 90 for t in full)
    assert all(t["error_percent"] == pytest.approx(base_error(t) * (1 + 30 / 90))
               for t in full)
    # stopped children: an estimate, exact once two children calibrated the ratio
    ratio = {0: (1 + 30 / 90) / (1 + 30 / 10), 1: (1 + 30 / 90) / (1 + 30 / 30)}
    late = [t for t in stopped if t["trial"] > max(f["trial"] for f in full[:2])]
    assert late
    for t in late:
        assert t["estimated"] and t["rung_error_percent"] == pytest.approx(
            base_error(t) * (1 + 30 / BUDGET.rung_steps(t["rung"])))
        assert t["error_percent"] == pytest.approx(t["rung_error_percent"] * ratio[t["rung"]])
    # the best is a child trained to the full budget, never an estimate
    assert r.best["status"] == "ok"
    assert r.best["error_percent"] == min(t["error_percent"] for t in full)
    fid = r.summary()["fidelity"]
    assert fid["trainings_per_rung"][0] == 20 and fid["trainings_per_rung"][2] == len(full)
    assert fid["child_steps"] == sum(t["steps"] for t in full + stopped)
    assert fid["saving"] == pytest.approx(20 * 90 / fid["child_steps"])
    assert fid["estimate"][0]["median_error_percent"] == pytest.approx(0, abs=1e-9)


def test_the_estimate_is_the_rung_error_until_two_children_calibrate_it():
    cal = Calibration(3)
    assert cal.estimate(0, 10.0) == 10.0
    cal.add({0: 10.0, 1: 6.0}, 5.0)
    assert cal.estimate(0, 4.0) == 4.0  # one pair: not yet
    cal.add({0: 20.0, 1: 12.0}, 6.0)
    assert cal.estimate(0, 4.0) == pytest.approx(4.0 * np.median([0.5, 0.3]))
    # left one out, the estimator as it was with one child less: with two, the rung error
    assert cal.quality()[0]["median_error_percent"] == pytest.approx(100 * np.median(
        [abs(10 - 5) / 5, abs(20 - 6) / 6]))
    cal.add({0: 10.0, 1: 5.0}, 4.0)
    quality = cal.quality()
    assert [q["children"] for q in quality] == [3, 3]
    ratios = [0.5, 0.3, 0.4]
    pairs = [(10, 5), (20, 6), (10, 4)]
    rel = [abs(e * np.median(ratios[:i] + ratios[i + 1:]) - f) / f
           for i, (e, f) in enumerate(pairs)]
    assert quality[0]["median_error_percent"] == pytest.approx(100 * np.median(rel))
    assert quality[0]["max_error_percent"] == pytest.approx(100 * max(rel))


@pytest.mark.slow  # over 10 s on 2 idle cores
def test_a_search_stopped_between_its_rung_and_journal_lines_resumes_to_the_same_journal(
        data, tmp_path, monkeypatch):
    c = Constraint("stm32f4", 3, 5e-3)
    kw = dict(constraint=c, space=SPACE, method="rl", child_fn=budget_child, budget=BUDGET)
    search(data, tmp_path / "whole", trials=24, **kw)
    real, calls = _run.append_line, []

    def dies_at_the_12th_journal_line(path, record):
        if path.name == "journal.jsonl":
            calls.append(1)
            if len(calls) == 12:
                raise RuntimeError("killed")
        real(path, record)

    monkeypatch.setattr(_run, "append_line", dies_at_the_12th_journal_line)
    with pytest.raises(RuntimeError, match="killed"):
        search(data, tmp_path / "split", trials=24, **kw)
    monkeypatch.setattr(_run, "append_line", real)
    before = read_journal(tmp_path / "split")
    assert len(before) == 11
    done_before = len(read_journal_file(tmp_path / "split" / "rungs.jsonl")) + sum(
        t["status"] == "ok" for t in before)
    count = tmp_path / "trainings"
    monkeypatch.setenv("PENNDYN_TEST_COUNT", str(count))
    search(data, tmp_path / "split", trials=24, resume=True, **{**kw, "child_fn": counting_child})
    trained = count.read_text().split() if count.exists() else []

    def strip(j):
        return [{k: v for k, v in t.items() if k != "seconds"} for t in j]

    assert strip(read_journal(tmp_path / "split")) == strip(read_journal(tmp_path / "whole"))
    assert strip(read_journal_file(tmp_path / "split" / "rungs.jsonl")) == strip(
        read_journal_file(tmp_path / "whole" / "rungs.jsonl"))
    # every rung journaled before the kill is reused, not trained again (the one training
    # whose journal line the kill cut may be)
    whole = len(read_journal_file(tmp_path / "whole" / "rungs.jsonl")) + sum(
        t["status"] == "ok" for t in read_journal(tmp_path / "whole"))
    assert whole - done_before <= len(trained) <= whole - done_before + 1


@pytest.mark.slow  # over 10 s on 2 idle cores
def test_the_search_reports_its_seed_noise_against_the_gaps(data, tmp_path, monkeypatch):
    c = Constraint("stm32f4", 3, 5e-3)
    r = search(data, tmp_path / "s", constraint=c, space=SPACE, method="random", trials=24,
               child_fn=budget_child, budget=BUDGET, noise_seeds=2)
    noise = r.summary()["noise"]
    assert noise["architecture"] == {k: r.best[k] for k in ("hidden", "alpha")}
    assert len(noise["errors"]) == 3 and noise["spread"] == pytest.approx(0)  # no seed effect
    assert noise["gap_to_tenth"] > 0 and noise["verdict"].startswith("merit")
    saved = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert saved["noise"]["errors"] == noise["errors"]
    assert not (tmp_path / "s" / "noise").exists()
    # a search resumed after it ended reuses its measurement: nothing is trained again
    count = tmp_path / "trainings"
    monkeypatch.setenv("PENNDYN_TEST_COUNT", str(count))
    again = search(data, tmp_path / "s", constraint=c, space=SPACE, method="random",
                   trials=24, child_fn=counting_child, budget=BUDGET, noise_seeds=2,
                   resume=True)
    assert not count.exists() and again.summary()["noise"] == noise
    # more seeds than measured: trained
    more = search(data, tmp_path / "s", constraint=c, space=SPACE, method="random",
                  trials=24, child_fn=counting_child, budget=BUDGET, noise_seeds=3,
                  resume=True)
    assert len(count.read_text().split()) == 3 and len(more.noise["errors"]) == 4


def test_search_cli_takes_the_child_budget_and_resumes_with_it(data, tmp_path, capsys):
    out = tmp_path / "s"
    args = ["search", str(data), "--trials", "6", "--child-steps", "9", "--rungs", "2",
            "--eta", "3", "--widths", "0,8", "--max-layers", "1", "--alphas", "1,10",
            "--noise-seeds", "0", "--out", str(out)]
    assert main(args) == 0
    saved = json.loads((out / "search.json").read_text())
    assert saved["budget"]["steps"] == 9 and saved["budget"]["rungs"] == 2
    text = capsys.readouterr().out
    assert "multi-fidelity: steps [3, 9]" in text
    assert main(["search", "--resume", str(out), "--trials", "8", "--noise-seeds", "0"]) == 0
    assert len(read_journal(out)) == 8
    assert main(args[:-2] + ["--child-steps", "5", "--rungs", "3", "--out",
                             str(tmp_path / "t")]) == 2
    assert "cannot be cut into 3 rungs" in capsys.readouterr().err


@pytest.mark.slow  # over 10 s on 2 idle cores
def test_a_table_trains_every_child_to_a_full_budget_of_steps(tmp_path):
    from penndyn.nas import build_table

    small = SearchSpace(widths=(0, 8), max_layers=1, alphas=(1.0, 10.0))
    kw = dict(robot="robot-a", workers=1, space=small, child_fn=budget_child)
    with pytest.raises(SearchError, match="one rung"):
        build_table(tmp_path / "t.json", budget=BUDGET, **kw)
    table = build_table(tmp_path / "t.json", budget=ChildBudget(steps=90, rungs=1),
                        trajectories=3, **kw)
    # the children got the full budget: their error is the 90-step one
    assert [e["error_percent"] for e in table["entries"]] == pytest.approx(
        [base_error(e) * (1 + 30 / 90) for e in table["entries"]])
    assert table["budget"]["steps"] == 90 and table["data"]["trajectories"] == 3
    # a table of the shipped tables' budget and data records what they record
    old = build_table(tmp_path / "o.json", **kw)
    assert "data" not in old and "steps" not in old["budget"]
    with pytest.raises(SearchError, match="budget, data"):
        build_table(tmp_path / "r.json", budget=ChildBudget(steps=90, rungs=1), reuse=old,
                    trajectories=3, **kw)
