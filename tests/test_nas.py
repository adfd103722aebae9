"""Architecture search: the space, the searchers, the journal, resume and worker failures."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np
import pytest
import torch

from penndyn.cli import main
from penndyn.errors import PenndynError
from penndyn.nas import (
    Architecture,
    ChildBudget,
    Constraint,
    Reward,
    RLController,
    SearchError,
    SearchSpace,
    build_table,
    compare_methods,
    make_searcher,
    read_journal,
    search,
)
from penndyn.nas._run import read_journal_file

SMALL_SPACE = SearchSpace(widths=(0, 8, 16), max_layers=2, alphas=(1.0, 10.0))


def fake_child(data_path, arch, dof, friction_hidden, budget, seed, folder):
    """A child whose error is a known function of its architecture (no training)."""
    a = Architecture.from_dict(arch)
    if os.environ.get("PENNDYN_TEST_CRASH") == "x".join(map(str, a.hidden)):
        marker = os.environ["PENNDYN_TEST_CRASH_MARKER"]
        if not os.path.exists(marker):  # die once in the whole run: the retries succeed
            open(marker, "w").close()
            os._exit(9)
    return {"error_percent": 1.0 + abs(sum(a.hidden) - 24) / 8 + abs(np.log10(a.alpha) - 1),
            "seconds": 0.0}


def always_crash(data_path, arch, dof, friction_hidden, budget, seed, folder):
    os._exit(9)


def split_child(data_path, arch, dof, friction_hidden, budget, seed, folder):
    """A child whose error reports the split seed (integer part) and its own seed."""
    return {"error_percent": 1.0 + budget["split_seed"] + 1e-3 * seed, "seconds": 0.0}


def test_space_encodes_and_rejects_bad_spaces():
    space = SearchSpace()
    archs = space.architectures()
    assert len(archs) == (5 + 25 + 125 + 625) * 7 == len(set(archs))
    for a in archs[::97]:
        assert space.decode(space.encode(a)) == a
    with pytest.raises(SearchError, match="no layer width"):
        SearchSpace(widths=(0,))
    with pytest.raises(SearchError, match="alphas"):
        SearchSpace(alphas=())


def test_deadline_no_architecture_meets_is_an_error_before_training():
    with pytest.raises(SearchError, match="no architecture .* meets"):
        Constraint("arduino-mega", 3, 1e-3).check(SMALL_SPACE)


def test_reward_is_eq15():
    r = Reward(lam=10, penalty=100)
    assert r(2.0, False) == 80.0 and r(2.0, True) == -100.0
    assert Reward(use_latency=False)(2.0, True) == 80.0
    assert Reward(lam=10)(5.0, True) == -1000.0  # default penalty: 100 lam


@pytest.mark.parametrize("method", ["rl", "random", "tpe"])
def test_searchers_propose_valid_architectures(method):
    s = make_searcher(method, SMALL_SPACE, seed=1)
    valid = set(SMALL_SPACE.architectures())
    for _ in range(20):
        a = s.propose()
        assert a in valid
        s.observe(a, 50.0)


def test_rl_controller_learns_the_best_architecture():
    """Rewarded by closeness to one architecture, the policy moves its mass there (it
    sees each architecture once per pass over the space: no repeats)."""
    space = SearchSpace(widths=(0, 8, 16, 32), max_layers=2, alphas=(1.0, 10.0, 100.0))
    best = Architecture((16, 8), 10.0)
    code = space.encode(best)
    p_best = []
    for seed in range(3):
        rl = make_searcher("rl", space, seed=seed)
        with torch.no_grad():
            assert abs(float(rl.log_probability(code).exp()) - 1 / 36) < 0.02  # near uniform
        for _ in range(300):
            a = rl.propose()
            rl.observe(a, 100.0 - 30 * sum(x != y for x, y in zip(space.encode(a), code,
                                                                   strict=True)))
        with torch.no_grad():
            p_best.append(float(rl.log_probability(code).exp()))
    # the policy's probability of the best (uniform: 1/36); benchmarks/nas_tune.py asks
    # 0.5 of a setting on 6 seeds
    assert np.mean(p_best) > 0.5, p_best


def _marginal(rl, space, keep):
    """The policy's probability of the architectures for which ``keep`` holds."""
    with torch.no_grad():
        return sum(float(rl.log_probability(space.encode(a)).exp())
                   for a in space.architectures() if keep(a))


def _alpha_marginal(rl, space, alpha):
    return _marginal(rl, space, lambda a: a.alpha == alpha)


@pytest.mark.parametrize("alpha_first", [True, False])
def test_rl_controller_decides_alpha_first_or_last(alpha_first):
    """The policy is a distribution over architectures either way (it sums to 1), and the
    decision taken first (alpha, or the first layer) has the first head's softmax, from
    the start token alone, as its marginal."""
    space = SearchSpace(widths=(0, 8, 16), max_layers=2, alphas=(1.0, 10.0, 100.0))
    rl = RLController(space, seed=0, alpha_first=alpha_first)
    total = sum(_alpha_marginal(rl, space, a) for a in space.alphas)
    assert total == pytest.approx(1.0, abs=1e-5)
    assert rl.settings()["alpha_first"] is alpha_first
    indices = rl.sample_indices()
    assert space.decode(indices) in set(space.architectures())
    first_slot = len(rl.slots) - 1 if alpha_first else 0
    with torch.no_grad():
        first = torch.softmax(rl.heads[first_slot](rl.cell(rl.start)[0])[0], 0).tolist()
    if alpha_first:
        marginal = [_alpha_marginal(rl, space, a) for a in space.alphas]
    else:
        marginal = [_marginal(rl, space, lambda a, w=w: a.hidden[0] == w)
                    for w in rl.slots[0][1]]
    assert marginal == pytest.approx(first, abs=1e-5)


def test_rl_controller_learns_alpha_within_a_few_dozen_trials():
    """Rewarded by alpha alone (alpha = 10: 90, else 0, as eq. 15 for 1 % and 10 %
    error), the default controller puts most of its mass on alpha = 10 within 30 of the
    96 architectures (uniform: 1/3)."""
    space = SearchSpace(widths=(0, 8, 16, 32), max_layers=3, alphas=(1.0, 10.0, 100.0))
    p = []
    for seed in range(3):
        rl = make_searcher("rl", space, seed=seed)
        assert _alpha_marginal(rl, space, 10.0) == pytest.approx(1 / 3, abs=0.05)
        for _ in range(30):
            a = rl.propose()
            rl.observe(a, 90.0 if a.alpha == 10.0 else 0.0)
        p.append(_alpha_marginal(rl, space, 10.0))
    assert np.mean(p) > 0.6, p


def test_rl_controller_incumbent_term_pulls_the_widths_not_alpha():
    """The incumbent term raises the probability of the best architecture's widths given
    its alpha, and leaves alpha's head to REINFORCE: on a first observation (advantage
    0) the alpha head's update is the same with and without it."""
    space = SearchSpace(widths=(0, 8, 16, 32), max_layers=2, alphas=(1.0, 10.0, 100.0))
    plain = RLController(space, seed=3, incumbent_weight=0.0)
    pulled = RLController(space, seed=3, incumbent_weight=10.0)
    first = plain.propose()
    assert pulled.propose() == first
    for rl in (plain, pulled):
        rl.observe(first, 80.0)
    alpha_slot = len(space.slots()) - 1
    for a, b in zip(plain.heads[alpha_slot].parameters(),
                    pulled.heads[alpha_slot].parameters(), strict=True):
        assert torch.equal(a, b)
    for rl in (plain, pulled):
        rl.observe(Architecture((8,), first.alpha), 20.0)  # worse: not the incumbent
    assert pulled.incumbent[1] == space.encode(first)
    code = space.encode(first)
    with torch.no_grad():
        p_plain, p_pulled = (float(rl.log_probability(code, True).exp()) for rl in (plain, pulled))
    assert p_pulled > 1.5 * p_plain, (p_plain, p_pulled)


@pytest.mark.parametrize("method", ["rl", "random", "tpe"])
def test_searchers_do_not_repeat_before_the_space_is_exhausted(method):
    space = SearchSpace(widths=(0, 8, 16, 32), max_layers=2, alphas=(1.0, 10.0, 100.0))
    every = set(space.architectures())
    s = make_searcher(method, space, seed=3)
    seen = []
    for _ in range(len(every) + 5):
        a = s.propose()
        # a reward that pulls the searchers towards one architecture
        s.observe(a, 100.0 if a == Architecture((16, 8), 10.0) else 0.0)
        seen.append(a)
    if method == "tpe":  # TPE takes the best of 24 candidates: asked again, it may repeat
        assert len(set(seen[:10])) == 10  # its 10 random start-up trials
    else:
        assert set(seen[:len(every)]) == every  # each exactly once, then repeats


#: Every child trained to its (epoch) budget: the searches before multi-fidelity.
ONE_RUNG = ChildBudget(steps=None, rungs=1)


def test_search_journal_counts_and_caches(search_data, tmp_path):
    c = Constraint("stm32f4", 3, 5e-3)
    r = search(search_data, tmp_path / "s", constraint=c, space=SMALL_SPACE, method="random",
               trials=30, child_fn=fake_child, budget=ONE_RUNG)
    journal = read_journal(tmp_path / "s")
    assert [t["trial"] for t in journal] == list(range(30))
    trained = [Architecture.from_dict(t) for t in journal if t["trained"]]
    assert len(trained) == len(set(trained))  # repeats are answered from the journal
    assert r.summary()["cached"] == 30 - len(trained)
    assert r.best["error_percent"] == min(t["error_percent"] for t in journal)
    with pytest.raises(SearchError, match="--resume"):
        search(search_data, tmp_path / "s", constraint=c, space=SMALL_SPACE, method="random",
               trials=30, child_fn=fake_child)


def test_every_child_of_a_search_is_validated_on_the_same_split(search_data, tmp_path):
    """The children's initial weights differ (seed + trial) but their data split is the
    search's (seed): errors on different splits would rank the splits' luck."""
    c = Constraint("stm32f4", 3, 5e-3)
    search(search_data, tmp_path / "s", constraint=c, space=SMALL_SPACE, method="random",
           trials=6, seed=4, child_fn=split_child)
    errors = [t["error_percent"] for t in read_journal(tmp_path / "s")]
    assert len(errors) == 6
    assert [round(e) for e in errors] == [5] * 6  # 1 + split seed 4
    assert len({round(1e3 * (e - 5)) for e in errors}) == 6  # seeds 4 + trial: distinct


def test_resume_refuses_another_searcher_version(search_data, tmp_path):
    import json

    c = Constraint("stm32f4", 3, 5e-3)
    kw = dict(constraint=c, space=SMALL_SPACE, method="rl", child_fn=fake_child)
    search(search_data, tmp_path / "s", trials=3, **kw)
    settings = tmp_path / "s" / "search.json"
    saved = json.loads(settings.read_text())
    assert saved["searcher"]["learning_rate"] == 0.05
    assert saved["searcher"]["alpha_first"] is True
    saved["searcher"]["learning_rate"] = 0.01  # a journal of another controller
    settings.write_text(json.dumps(saved))
    with pytest.raises(SearchError, match="different settings: \\['searcher'\\]"):
        search(search_data, tmp_path / "s", trials=6, resume=True, **kw)
    assert len(read_journal(tmp_path / "s")) == 3


def test_over_deadline_trials_are_counted_not_trained(search_data, tmp_path):
    space = SearchSpace(widths=(0, 8, 128), max_layers=3, alphas=(1.0,))
    c = Constraint("stm32f4", 3, 1.2e-3)
    assert 0 < c.check(space) < len(space.architectures())
    search(search_data, tmp_path / "s", constraint=c, space=space, method="random",
           trials=25, child_fn=fake_child)
    journal = read_journal(tmp_path / "s")
    over = [t for t in journal if t["over_deadline"]]
    assert over and all(not t["trained"] and t["reward"] == -1000.0 for t in over)
    assert all(t["latency_ms"] <= 1.2 for t in journal if t["trained"])


@pytest.mark.slow
def test_a_dead_worker_is_retried_once_then_failed(search_data, tmp_path, monkeypatch):
    monkeypatch.setenv("PENNDYN_TEST_CRASH", "16")
    monkeypatch.setenv("PENNDYN_TEST_CRASH_MARKER", str(tmp_path / "crashed"))
    c = Constraint("stm32f4", 3, 5e-3)
    search(search_data, tmp_path / "a", constraint=c, space=SMALL_SPACE, method="random",
           trials=12, workers=2, child_fn=fake_child)
    journal = read_journal(tmp_path / "a")
    assert len(journal) == 12 and all(t["status"] != "failed" for t in journal)
    assert (tmp_path / "crashed").exists()  # a worker did die
    r = search(search_data, tmp_path / "b", constraint=c, space=SMALL_SPACE, method="random",
               trials=3, child_fn=always_crash)
    assert [t["status"] for t in r.trials] == ["failed"] * 3


@pytest.mark.slow  # over 10 s on 2 idle cores
def test_a_pool_broken_between_trials_is_rebuilt(search_data, tmp_path, monkeypatch):
    """A worker can die after the last wait and before the next submit: the submit then
    raises BrokenProcessPool, and the search rebuilds the pool and goes on."""
    from penndyn.nas import _run

    calls = []

    class FlakyPool(_run.ProcessPoolExecutor):
        def submit(self, *args, **kwargs):
            calls.append(1)
            if len(calls) == 5:
                raise BrokenProcessPool("a worker died")
            return super().submit(*args, **kwargs)

    monkeypatch.setattr(_run, "ProcessPoolExecutor", FlakyPool)
    c = Constraint("stm32f4", 3, 5e-3)
    search(search_data, tmp_path / "a", constraint=c, space=SMALL_SPACE, method="random",
           trials=8, workers=2, child_fn=fake_child)
    journal = read_journal(tmp_path / "a")
    assert len(journal) == 8 and all(t["status"] in ("ok", "stopped") for t in journal)
    assert len(calls) > 8  # the refused trial was submitted again


@pytest.mark.slow
def test_search_resumes_after_a_kill(search_data, tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "penndyn", "search", str(search_data), "--trials", "30",
           "--epochs", "5", "--method", "rl", "--widths", "0,8,16,32", "--max-layers", "3",
           "--alphas", "1,10,100", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 1200  # a bound for a hang only: a loaded machine is slow
    while time.time() < deadline and len(read_journal(out)) < 2:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = read_journal(out)
    assert 2 <= len(before) < 30
    resume = [sys.executable, "-m", "penndyn", "search", "--resume", str(out)]
    assert subprocess.run(resume, capture_output=True, timeout=1800).returncode == 0
    after = read_journal(out)
    assert after[:len(before)] == before  # nothing finished is lost or rewritten
    assert [t["trial"] for t in after] == list(range(30))
    trained = [(tuple(t["hidden"]), t["alpha"]) for t in after if t["trained"]]
    assert len(trained) == len(set(trained))  # nothing trained twice
    assert (out / "best" / "weights.safetensors").exists()
    assert (out / "controller.safetensors").exists()


@pytest.mark.slow
def test_controller_state_restores_exactly(search_data, tmp_path):
    """Resuming from the journaled controller state continues as if never stopped."""
    c = Constraint("stm32f4", 3, 5e-3)
    kw = dict(constraint=c, space=SMALL_SPACE, method="rl", child_fn=fake_child)
    search(search_data, tmp_path / "whole", trials=20, **kw)
    search(search_data, tmp_path / "split", trials=8, **kw)
    search(search_data, tmp_path / "split", trials=20, resume=True, **kw)
    strip = [{k: v for k, v in t.items() if k != "seconds"}
             for t in read_journal(tmp_path / "whole")]
    assert strip == [{k: v for k, v in t.items() if k != "seconds"}
                     for t in read_journal(tmp_path / "split")]


@pytest.mark.slow  # about 9 s on 2 idle cores
def test_a_killed_table_build_resumes(tmp_path, monkeypatch):
    out = tmp_path / "table.json"
    kw = dict(robot="robot-a", workers=1, repeats=2, space=SMALL_SPACE)
    monkeypatch.setenv("PENNDYN_TEST_CRASH", "16x8")
    monkeypatch.setenv("PENNDYN_TEST_CRASH_MARKER", str(tmp_path / "crashed"))
    with pytest.raises(BrokenProcessPool):
        build_table(out, child_fn=fake_child, **kw)
    runs = tmp_path / ".table.json.work" / "runs.jsonl"
    done = len(runs.read_text().splitlines())
    assert 0 < done < 24 and not out.exists()
    seen = []
    table = build_table(out, child_fn=fake_child, progress=seen.append, **kw)
    assert [e.done for e in seen[:-1]] == list(range(done + 1, 25))  # only those not journaled
    assert {e.total for e in seen} == {24} and seen[-1].state == "done"
    assert len(table["entries"]) == 12 and not runs.parent.exists()
    for e in table["entries"]:
        assert len(e["error_runs"]) == 2 and e["error_percent"] == np.mean(e["error_runs"])
    with pytest.raises(SearchError, match="other settings"):
        runs.parent.mkdir()
        (runs.parent / "settings.json").write_text("{}")
        build_table(out, child_fn=fake_child, **kw)


@pytest.mark.slow
def test_a_table_build_skips_the_deadline_and_reuses_a_smaller_table(tmp_path):
    kw = dict(robot="robot-a", workers=1, repeats=1, deadline_ms=0.115, child_fn=fake_child)
    small = SearchSpace(widths=(0, 8), max_layers=2, alphas=(1.0, 10.0))
    first = build_table(tmp_path / "small.json", space=small, **kw)
    assert all(e["trained"] for e in first["entries"])  # 8 and 8x8: within 0.115 ms
    for e in first["entries"]:
        e["error_runs"] = [42.0]  # so that a retrained run would show
    seen = []
    big = build_table(tmp_path / "big.json", space=SMALL_SPACE, reuse=first,
                      progress=lambda e: e.state == "running" and seen.append(
                          tuple(e.info["record"]["hidden"])), **kw)
    assert seen == [(16,), (16,)]  # only the new architectures within the deadline
    assert big["reused_runs"] == 4
    by_arch = {tuple(e["hidden"]): e for e in big["entries"] if e["alpha"] == 1.0}
    assert by_arch[(8,)]["error_runs"] == [42.0] and by_arch[(8, 8)]["error_percent"] == 42.0
    for hidden in ((8, 16), (16, 8), (16, 16)):
        e = by_arch[hidden]
        assert e["latency_ms"] > 0.115 and not e["trained"] and e["error_percent"] is None
    result = compare_methods(big, ("random",), seeds=3)
    assert result["feasible"] == 6 and result["best_error_percent"] == 2.0  # 16, alpha 10
    with pytest.raises(SearchError, match="seed"):
        build_table(tmp_path / "other.json", space=SMALL_SPACE, reuse=first,
                    **{**kw, "seed": 1})
    every = build_table(tmp_path / "every.json", space=SMALL_SPACE, train_over_deadline=True,
                        **kw)
    assert all(e["trained"] and e["error_percent"] > 0 for e in every["entries"])


def test_compare_on_a_synthetic_table(tmp_path, capsys):
    space = SearchSpace(widths=(0, 8, 32), max_layers=2, alphas=(1.0, 10.0, 100.0))
    entries = [{**a.to_dict(), "error_percent": 1 + abs(sum(a.hidden) - 40) / 8
                + abs(np.log10(a.alpha) - 1), "latency_ms": 0.1 * sum(a.hidden)}
               for a in space.architectures()]
    table = {"space": {"widths": [0, 8, 32], "max_layers": 2, "alphas": [1.0, 10.0, 100.0]},
             "deadline_ms": 5.0, "target": "stm32f4", "entries": entries}
    result = compare_methods(table, ("rl", "random"), seeds=5)
    best = min(e["error_percent"] for e in entries if e["latency_ms"] <= 5.0)
    goal = {(tuple(e["hidden"]), e["alpha"]) for e in entries
            if e["latency_ms"] <= 5.0 and e["error_percent"] <= best * 1.05}
    assert result["best_error_percent"] == best and result["at_goal"] == len(goal)
    # random search's counts, replayed here: the first proposal that is at the goal
    from penndyn.nas import make_searcher

    for seed, count in enumerate(result["methods"]["random"]["trials"]):
        searcher, trial = make_searcher("random", space, seed), 0
        while True:
            trial += 1
            arch = searcher.propose()
            searcher.observe(arch, 0.0)
            if (tuple(arch.hidden), arch.alpha) in goal:
                break
        assert count == trial, (seed, count, trial)
    for r in result["methods"].values():
        assert r["unsolved"] == 0 and r["median"] == float(np.median(r["trials"]))
    # without random search, the CLI's verdict rests on random search's exact median
    path = tmp_path / "table.json"
    path.write_text(json.dumps(table))
    assert main(["nas-bench", "compare", "--table", str(path), "--seeds", "3",
                 "--methods", "rl", "--json", str(tmp_path / "r.json")]) == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "rl: 3/3 runs" in captured.err  # progress
    saved = json.loads((tmp_path / "r.json").read_text())
    assert saved["random_over_rl"] is None and "nan" not in out
    exact = saved["random_exact_median"] / saved["methods"]["rl"]["median"]
    assert f"exact random median / rl: {exact:.2f}" in out
    for bad, says in ((["--seeds", "0"], "--seeds: must be >= 1"),
                      (["--max-trials", "0"], "--max-trials: must be >= 1"),
                      (["--tolerance", "-0.1"], "--tolerance: must be >= 0")):
        assert main(["nas-bench", "compare", "--table", str(path), *bad]) == 2
        assert says in capsys.readouterr().err


def test_bench_build_cli_rejects_a_space_without_widths(tmp_path, capsys):
    assert main(["nas-bench", "build", "--widths", "0", "--out",
                 str(tmp_path / "t.json")]) == 2
    assert "no layer width" in capsys.readouterr().err and not list(tmp_path.iterdir())
    assert main(["nas-bench", "build", "--reuse", str(tmp_path / "missing.json"), "--out",
                 str(tmp_path / "t.json")]) == 2
    assert "not a readable table" in capsys.readouterr().err and not list(tmp_path.iterdir())


def test_search_cli_bad_input(capsys, search_data, tmp_path):
    assert main(["search", str(search_data), "--deadline-ms", "0.001", "--out",
                 str(tmp_path / "x")]) == 2
    assert "no architecture" in capsys.readouterr().err
    assert main(["search", str(search_data), "--widths", "0", "--out", str(tmp_path / "y")]) == 2
    assert "no layer width" in capsys.readouterr().err
    assert main(["search", str(search_data), "--ray", "127.0.0.1:1", "--out",
                 str(tmp_path / "z")]) == 2
    assert not (tmp_path / "x").exists() and not (tmp_path / "z").exists()


@pytest.fixture()
def ray_cluster(tmp_path):
    """A local Ray head bound to 127.0.0.1 with 2 CPUs and a token of its own."""
    import secrets
    import shutil
    import socket
    import tempfile

    if shutil.which("ray") is None:
        pytest.skip("Ray is not installed (pip install 'penndyn[ray]')")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(16)}
    short = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # Ray's socket paths must be short
    start = subprocess.run(["ray", "start", "--head", "--node-ip-address=127.0.0.1",
                            f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                            "--disable-usage-stats", f"--temp-dir={short}"],
                           env=env, capture_output=True, text=True, timeout=1800)
    assert start.returncode == 0, start.stderr[-500:]
    try:
        yield f"127.0.0.1:{port}", env
    finally:
        subprocess.run(["ray", "stop", "--force"], env=env, capture_output=True, timeout=1800)
        shutil.rmtree(short, ignore_errors=True)


@pytest.mark.slow
def test_search_on_a_local_ray_cluster(ray_cluster, search_data, tmp_path):
    address, env = ray_cluster
    out = tmp_path / "ray-run"
    cmd = [sys.executable, "-m", "penndyn", "search", str(search_data), "--trials", "5",
           "--epochs", "2", "--widths", "0,8,16", "--max-layers", "2", "--alphas", "1,10",
           "--ray", address, "--out", str(out)]
    # the limits only stop a hang: 5 trials took 6 minutes on a loaded machine before Ray
    # reused its workers (each trial a fresh actor importing torch)
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3600)
    assert run.returncode == 0, run.stderr[-800:]
    journal = read_journal(out)
    assert [t["trial"] for t in journal] == list(range(5))
    assert all(t["status"] in ("ok", "cached") for t in journal)
    assert (out / "best" / "weights.safetensors").exists()
    # a wrong token is a clear error, and nothing is written to the journal
    bad = {**env, "RAY_AUTH_TOKEN": "0" * 32}
    run = subprocess.run(cmd[:-1] + [str(tmp_path / "bad")], env=bad, capture_output=True,
                         text=True, timeout=3600)
    assert run.returncode == 2 and "Ray cluster" in run.stderr
    assert read_journal(tmp_path / "bad") == []


@pytest.mark.slow
def test_ray_trains_the_same_multi_fidelity_children_as_the_local_pool(ray_cluster,
                                                                       search_data, tmp_path):
    """Every rung of a child is a Tune trial proposed and promoted by penndyn: the same
    architectures per trial, the same rung errors (child trainings are deterministic) and
    the same promotion rule as the local pool."""
    address, env = ray_cluster
    args = ["search", str(search_data), "--trials", "8", "--method", "random",
            "--child-steps", "32", "--rungs", "2", "--eta", "4", "--widths", "0,8,16",
            "--max-layers", "2", "--alphas", "1,10", "--noise-seeds", "0"]
    local = tmp_path / "local"
    run = subprocess.run([sys.executable, "-m", "penndyn", *args, "--workers", "2", "--out",
                          str(local)], capture_output=True, text=True, timeout=3600)
    assert run.returncode == 0, run.stderr[-800:]
    remote = tmp_path / "ray"
    run = subprocess.run([sys.executable, "-m", "penndyn", *args, "--ray", address, "--out",
                          str(remote)], env=env, capture_output=True, text=True, timeout=3600)
    assert run.returncode == 0, run.stderr[-800:]

    def rungs(folder):
        lines = read_journal_file(folder / "rungs.jsonl")
        return {(x["trial"], tuple(x["hidden"]), x["alpha"]): x["error_percent"]
                for x in lines if x["rung"] == 0}

    def trials(folder):
        return {t["trial"]: (tuple(t["hidden"]), t["alpha"]) for t in read_journal(folder)}

    assert trials(remote) == trials(local) and len(trials(local)) == 8
    assert rungs(remote) == rungs(local) and len(rungs(local)) == 8
    journal = read_journal(remote)
    assert {t["status"] for t in journal} <= {"ok", "stopped"}
    assert all(t["steps"] in (8, 8 + 32) for t in journal)
    assert (remote / "best" / "weights.safetensors").exists()


def test_random_search_exact_median_matches_sampling():
    from penndyn.nas._bench import random_search_median

    rng = np.random.default_rng(0)
    for n, k in [(273, 1), (273, 2), (50, 4), (7, 7)]:
        goals = np.zeros(n, bool)
        goals[:k] = True
        first = [int(np.argmax(goals[rng.permutation(n)])) + 1 for _ in range(4000)]
        assert abs(random_search_median(n, k) - np.median(first)) <= max(1, 0.05 * n / k)
    with pytest.raises(ValueError):
        random_search_median(10, 0)


def writing_child(data_path, arch, dof, friction_hidden, budget, seed, folder):
    """Each trial better than the last (its seed is the search's plus the trial id), and
    a child folder that says which trial it was."""
    out = {"error_percent": 100.0 / seed, "seconds": 0.0}
    Path(folder).mkdir(parents=True, exist_ok=True)
    (Path(folder) / "child.json").write_text(json.dumps({"seed": seed, **out}))
    return out


class Killed(BaseException):
    """Stands for SIGKILL."""


@pytest.mark.slow
@pytest.mark.parametrize("cut", ["before", "between", "after"])
def test_best_follows_the_journal_after_a_kill_in_its_swap(search_data, tmp_path, monkeypatch,
                                                           cut):
    from penndyn import _folders

    c = Constraint("stm32f4", 3, 1e9)
    kw = dict(constraint=c, space=SMALL_SPACE, method="random", trials=14, seed=3,
              child_fn=writing_child)
    real_swap, calls = _folders.swap_in, {"n": 0}

    def counting(staging, folder):
        calls["n"] += 1
        real_swap(staging, folder)

    monkeypatch.setattr(_folders, "swap_in", counting)
    reference = search(search_data, tmp_path / "ref", **kw)
    last, calls["n"] = calls["n"], 0
    assert last >= 2  # best/ is replaced at least once

    def swap(staging, folder):
        calls["n"] += 1
        if calls["n"] < last:  # the last new best is cut
            return real_swap(staging, folder)
        if cut == "between":
            os.replace(folder, tempfile.mkdtemp(prefix=".best.old-", dir=folder.parent))
        elif cut == "after":
            real_swap(staging, folder)
        raise Killed

    monkeypatch.setattr(_folders, "swap_in", swap)
    with pytest.raises(Killed):
        search(search_data, tmp_path / "cut", **kw)
    monkeypatch.setattr(_folders, "swap_in", real_swap)
    mine = tmp_path / "cut" / ".best.old-mine"  # a name like swap_in's, not penndyn's
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    resumed = search(search_data, tmp_path / "cut", resume=True, **kw)
    assert (mine / "notes.txt").read_text() == "mine"
    shutil.rmtree(mine)
    assert resumed.best["trial"] == reference.best["trial"]
    child = json.loads((tmp_path / "cut" / "best" / "child.json").read_text())
    assert child["seed"] == 3 + reference.best["trial"]  # best/ is the journal's best
    hidden = sorted(p.name for p in (tmp_path / "cut").iterdir() if p.name.startswith(".best"))
    assert hidden == []


def sleeping_child(data_path, arch, dof, friction_hidden, budget, seed, folder):
    """Writes its process id beside the search folder, then trains for a minute."""
    (Path(folder).parents[1].parent / f"worker-{os.getpid()}.pid").write_text("")
    time.sleep(60)
    return {"error_percent": 1.0, "seconds": 60.0}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux's")
def test_workers_die_with_a_killed_search(search_data, tmp_path):
    script = tmp_path / "run_search.py"
    script.write_text(
        "import sys\n"
        f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from test_nas import sleeping_child, SMALL_SPACE\n"
        "from penndyn.nas import Constraint, search\n"
        "if __name__ == '__main__':\n"
        f"    search({str(search_data)!r}, {str(tmp_path / 's')!r}, "
        "constraint=Constraint('stm32f4', 3, 1e9), space=SMALL_SPACE, method='random', "
        "trials=2, workers=2, child_fn=sleeping_child)\n")
    proc = subprocess.Popen([sys.executable, str(script)], stderr=subprocess.DEVNULL)
    deadline = time.time() + 1200
    while time.time() < deadline and len(list(tmp_path.glob("worker-*.pid"))) < 2:
        time.sleep(0.2)
    workers = [int(p.stem.split("-")[1]) for p in tmp_path.glob("worker-*.pid")]
    assert len(workers) == 2
    proc.kill()  # SIGKILL the search alone, not its process group
    proc.wait()

    def alive(pid):
        try:
            state = Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0]
        except (FileNotFoundError, IndexError):
            return False
        return state not in "ZX"

    deadline = time.time() + 120
    while time.time() < deadline and any(alive(p) for p in workers):
        time.sleep(0.1)
    assert not any(alive(p) for p in workers)


@pytest.mark.slow
def test_force_replaces_penndyns_search_only_and_only_after_it_ended(search_data, tmp_path):
    from penndyn import _folders

    c = Constraint("stm32f4", 3, 1e9)
    kw = dict(constraint=c, space=SMALL_SPACE, method="random", trials=4,
              child_fn=writing_child)
    out = tmp_path / "s"
    search(search_data, out, seed=1, **kw)
    assert json.loads((out / _folders.MANIFEST).read_text())["status"] == "complete"
    assert (out / "summary.json").exists() and (out / "search.png").exists()
    with pytest.raises(SearchError, match="--force"):
        search(search_data, out, seed=2, **kw)
    replaced = search(search_data, out, seed=2, force=True, **kw)
    assert replaced.folder == out and json.loads((out / "search.json").read_text())["seed"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [".s.lock", "s"]  # nothing beside
    (out / "notes.txt").write_text("mine")
    with pytest.raises(PenndynError, match="notes.txt"):
        search(search_data, out, seed=3, force=True, **kw)
    assert (out / "notes.txt").read_text() == "mine"
    assert json.loads((out / "search.json").read_text())["seed"] == 2


@pytest.mark.slow
def test_a_full_disk_at_every_write_of_a_search_then_resume(search_data, tmp_path,
                                                            monkeypatch):
    """ENOSPC at each fsync of the search's own process (journal lines, manifests,
    settings, the best/ copy, the controller state): the error reaches the caller, and
    once space is back --resume ends with the journal and best/ of an uninterrupted run."""
    import errno
    import stat

    c = Constraint("stm32f4", 3, 1e9)
    kw = dict(constraint=c, space=SMALL_SPACE, method="rl", trials=3, seed=3,
              child_fn=writing_child)
    real, calls = os.fsync, {"n": 0, "fail": None}

    def fsync(fd):
        if stat.S_ISREG(os.fstat(fd).st_mode):
            calls["n"] += 1
            if calls["n"] == calls["fail"]:
                raise OSError(errno.ENOSPC, "No space left on device")
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    reference = search(search_data, tmp_path / "ref", **kw)
    writes = calls["n"]
    print("fsyncs of a 3-trial search:", writes)
    assert writes >= 10
    strip = [{k: v for k, v in t.items() if k != "seconds"}
             for t in read_journal(tmp_path / "ref")]
    for k in range(1, writes + 1):
        out = tmp_path / f"k{k}"
        calls["n"], calls["fail"] = 0, k
        with pytest.raises(OSError, match="No space left"):
            search(search_data, out, **kw)
        calls["fail"] = None
        resumed = search(search_data, out, resume=(out / "search.json").exists(), **kw)
        assert [{k_: v for k_, v in t.items() if k_ != "seconds"}
                for t in read_journal(out)] == strip, k
        assert resumed.best["trial"] == reference.best["trial"], k
        child = json.loads((out / "best" / "child.json").read_text())
        assert child["seed"] == 3 + reference.best["trial"], k
        assert not [p.name for p in out.rglob("*") if p.name.endswith(".tmp")], k
