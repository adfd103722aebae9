"""The one progress interface: simulate, train and search report through it."""

from __future__ import annotations

import pytest

from penndyn import robots, sim, train
from penndyn.errors import PenndynError
from penndyn.models import ModelConfig
from penndyn.progress import NoProgress, ProgressEvent, Task, TqdmProgress, as_progress


def test_as_progress_takes_a_bool_or_a_callable():
    assert isinstance(as_progress(False), NoProgress)
    assert isinstance(as_progress(None), NoProgress)
    assert isinstance(as_progress(True), TqdmProgress)
    seen = []
    assert as_progress(seen.append) == seen.append
    with pytest.raises(PenndynError, match="progress must be"):
        as_progress(3)


def test_a_task_ends_with_done_or_stopped():
    seen: list[ProgressEvent] = []
    with Task(seen.append, "work", 2, "step") as task:
        task.step(1, loss=0.5)
        task.step(2)
    assert [(e.done, e.state) for e in seen] == [(1, "running"), (2, "running"), (2, "done")]
    assert seen[0].info == {"loss": 0.5} and seen[0].total == 2 and seen[0].unit == "step"
    seen.clear()
    with pytest.raises(ValueError), Task(seen.append, "work", 2, "step") as task:
        task.step(1)
        raise ValueError
    assert seen[-1].state == "stopped" and seen[-1].done == 1


def test_the_tqdm_meter_draws_one_bar_per_task_and_closes_it(capsys):
    meter = TqdmProgress()
    meter(ProgressEvent("train penn (joint)", 3, 10, "epoch", {"val_loss": 0.125}))
    assert "train penn (joint)" in meter._bars
    meter(ProgressEvent("train penn (joint)", 10, 10, "epoch", {}, "done"))
    assert not meter._bars
    err = capsys.readouterr().err
    assert "train penn (joint)" in err and "val_loss=0.125" in err


def test_simulate_and_train_report_through_it():
    robot = robots.load("robot-a")
    refs = sim.random_trajectories(robot, 3, 2.0, "mixed", seed=1)
    events: list[ProgressEvent] = []
    data = sim.simulate(robot, refs, 2.0, 50.0, batch=2, progress=events.append)
    done = [e.done for e in events]
    assert {e.task for e in events} == {"simulate robot-a"}
    assert done == sorted(done) and events[-1].state == "done"
    assert events[-1].done == pytest.approx(6.0) and events[0].total == pytest.approx(6.0)
    events.clear()
    config = train.TrainConfig(epochs=3, static_epochs=2, refine_epochs=2, batch_size=64,
                               min_static=5, speed_tol=0.05, accel_tol=0.5)
    result = train.train(data, ModelConfig("tspenn", 3, hidden=(8,), gravity_hidden=(8,)),
                         config, progress=events.append)
    tasks = list(dict.fromkeys(e.task for e in events))
    assert tasks == ["train tspenn (gravity)", "train tspenn (dynamics)",
                     "train tspenn (refine)"]
    for name in tasks:
        mine = [e for e in events if e.task == name]
        steps = [e for e in mine if e.state == "running"]
        assert len(steps) == result.metrics["epochs_run"][name.split("(")[1][:-1]]
        assert all(e.info["val_loss"] >= 0 and e.info["train_loss"] >= 0 for e in steps)
        assert mine[-1].state == "done"
