"""ROS bags in: bags written with rosbags' own writers from a simulated arm, read back by
name, put on a uniform grid, filtered; every bad input a one-line error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from penndyn import robots, sim, train
from penndyn.cli import main
from penndyn.data import Dataset, Preprocessing, preprocess, read_bag
from penndyn.errors import DataError
from penndyn.metrics import torque_error_percent
from penndyn.models import ModelConfig, predict

STORAGES = ("ros2-sqlite3", "ros2-mcap", "ros1")


def write_bag(path: Path, storage: str, data: Dataset, names: list[str], *,
              order=None, jitter=0.0, drop=(), duplicate=(), swap=(), effort=True,
              velocity=True, torque_topic=None, extra_joint=None, t0=100.0, seed=0,
              overrides=None) -> Path:
    """A bag of ``data``'s samples as JointState messages on /joint_states.

    order: the joints' order in the messages (indices into names); jitter: uniform
    +-jitter s on the header stamps; drop: sample indices left out (a gap); duplicate:
    sample indices sent twice; swap: sample indices sent after their successor;
    effort=False: empty effort (the torque then goes to ``torque_topic`` as a
    Float64MultiArray when named); overrides: {(sample, field, joint): value} written
    in place of the logged value (NaN, say)."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    rng = np.random.default_rng(seed)
    ros1 = storage == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    state_type = store.types["sensor_msgs/msg/JointState"]
    header, stamp = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    array_type = store.types["std_msgs/msg/Float64MultiArray"]
    layout = store.types["std_msgs/msg/MultiArrayLayout"]
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    order = list(range(len(names))) if order is None else list(order)
    sequence = [i for i in range(len(data)) if i not in set(drop)]
    for i in swap:
        k = sequence.index(i)
        sequence[k], sequence[k + 1] = sequence[k + 1], sequence[k]
    for i in duplicate:
        sequence.insert(sequence.index(i), i)
    times = t0 + data.t + np.where(jitter > 0, rng.uniform(-jitter, jitter, len(data)), 0.0)
    if ros1:
        writer = Writer1(path)
    else:
        writer = Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP
                         if storage == "ros2-mcap" else StoragePlugin.SQLITE3)
    with writer:
        joints = writer.add_connection("/joint_states", state_type.__msgtype__, typestore=store)
        other = writer.add_connection("/tf_static", array_type.__msgtype__, typestore=store)
        torque = (writer.add_connection(torque_topic, array_type.__msgtype__, typestore=store)
                  if torque_topic else None)
        step = float(np.median(np.diff(data.t)))
        for k, i in enumerate(sequence):  # the bag records in arrival order
            ns = round(times[i] * 1e9)
            head = (header(seq=i, stamp=stamp(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="")
                    if ros1 else
                    header(stamp=stamp(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=""))
            msg_names = [names[j] for j in order] + ([extra_joint] if extra_joint else [])
            pad = [0.0] if extra_joint else []
            fields = {"position": data.q, "velocity": data.qd, "effort": data.tau_m}
            arrays = {f: np.array([v[i, j] for j in order] + pad, np.float64)
                      for f, v in fields.items()}
            for (sample, f, j), value in (overrides or {}).items():
                if sample == i:
                    arrays[f][order.index(j)] = value
            msg = state_type(
                header=head, name=msg_names, position=arrays["position"],
                velocity=arrays["velocity"] if velocity else np.array([], np.float64),
                effort=arrays["effort"] if effort else np.array([], np.float64))
            bag_ns = round((t0 + data.t[0] + k * step) * 1e9) + 500_000
            writer.write(joints, bag_ns, serialize(msg, state_type.__msgtype__))
            if torque is not None:
                arr = array_type(layout=layout(dim=[], data_offset=0), data=data.tau_m[i].copy())
                writer.write(torque, bag_ns, serialize(arr, array_type.__msgtype__))
        empty = array_type(layout=layout(dim=[], data_offset=0), data=np.zeros(1))
        writer.write(other, round(t0 * 1e9), serialize(empty, array_type.__msgtype__))
    return path


def bag_path(tmp_path: Path, storage: str, name: str = "log") -> Path:
    return tmp_path / (f"{name}.bag" if storage == "ros1" else name)


@pytest.fixture(scope="module")
def arm():
    return robots.load("robot-a")


@pytest.fixture(scope="module")
def log_data(arm):
    """One trajectory of 6 s at 100 Hz."""
    refs = sim.random_trajectories(arm, 1, 6.0, "mixed", seed=4)
    return sim.simulate(arm, refs, 6.0, rate=100.0, seed=4)


NO_FILTER = Preprocessing(cutoff={})


@pytest.mark.parametrize("storage", STORAGES)
def test_bag_gives_back_the_trajectory_by_name(storage, arm, log_data, tmp_path):
    """Shuffled joint order, duplicates, swapped messages, a foreign joint: q, qd, tau come
    back exactly at the logged stamps (grid = stamps), matched by name."""
    names = arm.joint_names
    path = write_bag(bag_path(tmp_path, storage), storage, log_data, names, order=[2, 0, 1],
                     duplicate=[10, 200], swap=[50, 300], extra_joint="gripper")
    log = read_bag(path, "/joint_states", names)
    assert log.counts["duplicates"] == 2 and log.counts["out_of_order"] == 2
    assert log.counts["used"] == len(log_data)
    data = preprocess(log, Preprocessing(rate=100.0, cutoff={}, derive="auto"))
    assert len(data) == len(log_data) and data.trajectory_ids.size == 1
    np.testing.assert_allclose(data.q, log_data.q, atol=1e-9)
    np.testing.assert_allclose(data.qd, log_data.qd, atol=1e-9)
    np.testing.assert_allclose(data.tau_m, log_data.tau_m, atol=1e-9)
    np.testing.assert_allclose(data.t, log_data.t, atol=1e-9)
    inner = slice(20, -20)  # qdd by Savitzky-Golay from the logged qd: near the simulator's
    err = np.sqrt(np.mean((data.qdd[inner] - log_data.qdd[inner]) ** 2))
    assert err < 0.05 * np.sqrt(np.mean(log_data.qdd[inner] ** 2))
    meta = data.metadata["import"]
    assert meta["joints"] == names and meta["storage"] == storage
    assert data.metadata["rate_hz"] == 100.0


def test_qdd_comes_from_the_logged_qd(arm, log_data, tmp_path):
    """With qd in the messages, qdd is its derivative (one differentiation): about half
    the error of qdd twice from q (derive="always"); the metadata says which."""
    path = write_bag(bag_path(tmp_path, "ros2-mcap"), "ros2-mcap", log_data, arm.joint_names)
    log = read_bag(path, "/joint_states", arm.joint_names)
    inner = slice(20, -20)
    errors = {}
    for derive in ("auto", "always"):
        data = preprocess(log, Preprocessing(rate=100.0, cutoff={}, derive=derive))
        errors[derive] = np.sqrt(np.mean((data.qdd[inner] - log_data.qdd[inner]) ** 2))
        derived = data.metadata["import"]["derived"]
        assert derived["qdd"]["from"] == ("qd" if derive == "auto" else "q")
        assert ("qd" in derived) == (derive == "always")
    assert errors["auto"] < 0.7 * errors["always"], errors


def test_jitter_and_a_gap_are_resampled_and_split(arm, log_data, tmp_path):
    """Stamps jittered by +-2 ms and a 0.3 s gap: two trajectories on the 100 Hz grid,
    q within the cubic interpolation error of the simulated trajectory."""
    names = arm.joint_names
    path = write_bag(tmp_path / "j", "ros2-mcap", log_data, names, jitter=0.002,
                     drop=range(300, 330), seed=1)
    log = read_bag(path, "/joint_states", names)
    data = preprocess(log, Preprocessing(rate=100.0, cutoff={}))
    assert data.trajectory_ids.size == 2
    assert data.metadata["import"]["counts"]["gaps"] == 1
    # compare with the truth at the grid's times: the simulated q between its samples
    t_abs = data.t + log.source["t0_s"] - 100.0  # back onto the simulation's clock
    truth = np.stack([np.interp(t_abs, log_data.t, log_data.q[:, j]) for j in range(3)], 1)
    # the stamps lie by up to 2 ms, so q is off by about qd x jitter (the spline through
    # points at slightly wrong times can overshoot that: twice it is the bound)
    bound = 2 * 0.002 * np.max(np.abs(log_data.qd), axis=0) + 1e-3
    assert np.all(np.abs(data.q - truth) <= bound)
    assert 1e-4 < data.metadata["import"]["raw"]["step_jitter_s"] < 2e-3


def test_torque_from_its_own_topic_and_empty_effort(arm, log_data, tmp_path):
    names = arm.joint_names
    path = write_bag(tmp_path / "t", "ros2-sqlite3", log_data, names, effort=False,
                     torque_topic="/motor_current")
    with pytest.raises(DataError, match="no effort.*--torque-topic"):
        read_bag(path, "/joint_states", names)
    with pytest.raises(DataError, match="no header stamps: use --stamps bag"):
        read_bag(path, "/joint_states", names, torque_topic="/motor_current")
    log = read_bag(path, "/joint_states", names, stamps="bag", torque_topic="/motor_current")
    data = preprocess(log, Preprocessing(rate=100.0, cutoff={},
                                         scale={"tau": "2.0"}))
    np.testing.assert_allclose(data.tau_m, 2.0 * log_data.tau_m, atol=1e-9)
    assert data.metadata["import"]["scale"]["tau"] == [2.0, 2.0, 2.0]


def test_filter_is_zero_phase_and_removes_noise(arm, log_data):
    """A 10 Hz Butterworth run forwards and backwards: the noise on tau drops, the
    signal keeps its phase (no lag against the clean torque)."""
    from penndyn.data import JointLog

    rng = np.random.default_rng(0)
    noisy = log_data.tau_m + 0.02 * rng.standard_normal(log_data.tau_m.shape)
    log = JointLog(tuple(arm.joint_names), log_data.t, log_data.q, log_data.qd, noisy)
    raw = preprocess(log, Preprocessing(cutoff={}))
    filtered = preprocess(log, Preprocessing(cutoff={"tau": 10.0}))
    inner = slice(30, -30)
    err = lambda d: np.sqrt(np.mean((d.tau_m[inner] - log_data.tau_m[inner]) ** 2))  # noqa: E731
    assert err(filtered) < 0.5 * err(raw)
    lags = range(-5, 6)
    x = filtered.tau_m[inner, 1] - filtered.tau_m[inner, 1].mean()
    y = log_data.tau_m[inner, 1] - log_data.tau_m[inner, 1].mean()
    best = max(lags, key=lambda k: float(np.dot(np.roll(x, k), y)))
    assert best == 0
    assert filtered.metadata["import"]["filter"]["cutoff_hz"]["tau"] == 10.0


def _bag_and_npz(arm, tmp_path):
    """Four simulated trajectories of 6 s at 100 Hz, as the npz and as imported from ROS 2
    MCAP bags (one per trajectory, shuffled joint order, no filter), and a held-out one."""
    refs = sim.random_trajectories(arm, 4, 6.0, "mixed", seed=7)
    data = sim.simulate(arm, refs, 6.0, rate=100.0, seed=7)
    held = sim.simulate(arm, sim.random_trajectories(arm, 1, 6.0, "mixed", seed=70), 6.0,
                        rate=100.0, seed=70)
    parts = []
    for tid in data.trajectory_ids:  # one bag per trajectory, imported, then joined
        one = data.select(data.trajectory == tid)
        path = write_bag(tmp_path / f"b{tid}", "ros2-mcap", one, arm.joint_names,
                         order=[1, 2, 0])
        parts.append(preprocess(read_bag(path, "/joint_states", arm.joint_names),
                                NO_FILTER))
    from_bag = Dataset(t=np.concatenate([p.t for p in parts]),
                       q=np.concatenate([p.q for p in parts]),
                       qd=np.concatenate([p.qd for p in parts]),
                       qdd=np.concatenate([p.qdd for p in parts]),
                       tau_m=np.concatenate([p.tau_m for p in parts]),
                       trajectory=np.concatenate([np.full(len(p), i) for i, p in
                                                  enumerate(parts)]))
    return data, from_bag, held


@pytest.mark.slow
def test_a_model_from_the_bag_is_as_good_as_from_the_npz(arm, tmp_path):
    """PENN trained from ROS 2 bags (shuffled joints, no filter) and from the simulator's
    npz, same budget: the same held-out torque error within 20 %."""
    data, from_bag, held = _bag_and_npz(arm, tmp_path)
    config = train.TrainConfig(epochs=150, patience=150, batch_size=64)
    errors = []
    for d in (data, from_bag):
        model = train.train(d, ModelConfig("penn", 3, hidden=(64, 64)), config).model
        pred = predict(model, held.q, held.qd, held.qdd)["total"]
        errors.append(torque_error_percent(pred, held.tau_m))
    assert errors[0] < 20  # a model that learned something, so the comparison means one
    assert errors[1] <= 1.2 * errors[0] + 0.2, errors


@pytest.mark.slow
def test_a_tspenn_from_the_bag_is_as_good_as_from_the_npz(tmp_path):
    """TS-PENN with the arm's URDF (the chain mass model), from the bags and from the
    npz, same budget: torque, g and f errors on held-out motion alike (measured: torque
    1.28 % npz / 1.41 % bag, g 0.004 / 0.018 %, f 1.95 / 2.11 %). The network TS-PENN
    is not stable enough on a test's data for this comparison (in an earlier probe on
    8 trajectories its held-out error ranged 8.8-17.1 % over three seeds)."""
    arm = robots.load("robot-friction")
    data, from_bag, held = _bag_and_npz(arm, tmp_path)
    config = train.chain_config(ModelConfig("tspenn", 3), arm)
    budget = train.TrainConfig(epochs=150, static_epochs=150, refine_epochs=50,
                               batch_size=64, patience=150, min_static=20, threads=1)
    scores = []
    for d in (data, from_bag):
        p = predict(train.train(d, config, budget).model, held.q, held.qd, held.qdd)
        scores.append((torque_error_percent(p["total"], held.tau_m),
                       100 * np.abs(p["gravity"] - held.g).mean() / np.abs(held.g).mean(),
                       100 * np.abs(p["friction"] - held.tau_f).mean()
                       / np.abs(held.tau_f).mean()))
    (npz_tau, npz_g, npz_f), (bag_tau, bag_g, bag_f) = scores
    assert npz_tau < 5 and npz_g < 1 and npz_f < 5, scores  # each learned the arm
    assert bag_tau <= 1.2 * npz_tau + 0.2 and bag_g <= 0.5 and bag_f <= 1.2 * npz_f + 0.5, \
        scores


BAD = [
    (["--topic", "/nope"], "no topic '/nope'; the bag has: /joint_states"),
    (["--topic", "/tf_static"], "no joint states"),
    (["--joints", "joint1,elbow,joint3"], "names joint(s) elbow"),
    (["--cutoff", "q=60"], "Nyquist"),
    (["--scale", "q=furlong"], "unknown unit 'furlong'"),
    (["--rate", "1", "--max-gap", "10"], "samples at 1 Hz"),
]


@pytest.mark.parametrize(("extra", "message"), BAD)
def test_bad_bag_input_is_one_line_and_writes_nothing(extra, message, arm, log_data,
                                                      tmp_path, capsys):
    path = write_bag(tmp_path / "bag", "ros2-mcap", log_data, arm.joint_names)
    out = tmp_path / "d.npz"
    args = ["data", "import", str(path), "--topic", "/joint_states", "--joints",
            ",".join(arm.joint_names), "--out", str(out)]
    for i in range(0, len(extra), 2):
        if extra[i] in args:
            args[args.index(extra[i]) + 1] = extra[i + 1]
        else:
            args += extra[i:i + 2]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not out.exists()


@pytest.mark.parametrize("damage", ["truncated", "unknown"])
def test_damaged_or_unknown_bags_are_one_line(damage, arm, log_data, tmp_path, capsys):
    if damage == "truncated":
        path = write_bag(tmp_path / "x.bag", "ros1", log_data, arm.joint_names)
        path.write_bytes(path.read_bytes()[: 400])
    else:
        path = tmp_path / "x.rec"
        path.write_bytes(b"not a bag")
    out = tmp_path / "d.npz"
    assert main(["data", "import", str(path), "--topic", "/joint_states", "--joints",
                 ",".join(arm.joint_names), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ("damaged" in err or "known storage" in err
                                    or "cannot read" in err), err
    assert not out.exists()


def with_crcs(folder: Path) -> Path:
    """The MCAP bag re-encoded by the mcap library, which stores chunk and data-section
    CRCs as rosbag2's MCAP plugin does (rosbags' writer stores none)."""
    import io

    from mcap.reader import make_reader
    from mcap.writer import Writer

    path = next(folder.glob("*.mcap"))
    reader = make_reader(io.BytesIO(path.read_bytes()))
    out = io.BytesIO()
    writer = Writer(out)
    header, summary = reader.get_header(), reader.get_summary()
    writer.start(profile=header.profile, library=header.library)
    schemas = {sid: writer.register_schema(sc.name, sc.encoding, sc.data)
               for sid, sc in summary.schemas.items()}
    channels = {cid: writer.register_channel(ch.topic, ch.message_encoding,
                                             schemas[ch.schema_id], ch.metadata)
                for cid, ch in summary.channels.items()}
    for _, channel, msg in reader.iter_messages(log_time_order=False):
        writer.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time,
                           msg.sequence)
    writer.finish()
    path.write_bytes(out.getvalue())
    return folder


def _storage_file(path: Path) -> Path:
    return path if path.is_file() else next(p for p in path.iterdir()
                                            if p.suffix in (".mcap", ".db3"))


def _import(path: Path, out: Path, *extra: str) -> int:
    return main(["data", "import", str(path), "--topic", "/joint_states", "--joints",
                 "joint1,joint2,joint3", "--out", str(out), *extra])


@pytest.mark.parametrize("storage", [*STORAGES, "ros2-mcap-crc"])
def test_a_damaged_bag_is_refused_whatever_the_storage(storage, arm, log_data, tmp_path,
                                                      capsys):
    """500 bytes overwritten in the middle of the bag (the issue's case: a 58 kB MCAP
    imported with exit 0, its last 11 of 300 messages gone). Refused, in one line, by
    the storage's own checks or by the messages read against the bag's count."""
    kind = storage.removesuffix("-crc")
    path = write_bag(bag_path(tmp_path, kind), kind, log_data, arm.joint_names)
    if storage.endswith("-crc"):
        with_crcs(path)
    assert _import(path, tmp_path / "clean.npz") == 0
    capsys.readouterr()
    target = _storage_file(path)
    raw = bytearray(target.read_bytes())
    middle = len(raw) // 2
    raw[middle:middle + 500] = np.random.default_rng(0).integers(0, 256, 500,
                                                                  np.uint8).tobytes()
    target.write_bytes(bytes(raw))
    out = tmp_path / "d.npz"
    assert _import(path, out) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "damaged" in err, err
    assert not out.exists()


def test_a_bag_short_of_its_own_count_is_refused(arm, log_data, tmp_path, capsys):
    """Messages the index no longer reaches: the metadata's count says so."""
    path = write_bag(bag_path(tmp_path, "ros2-mcap"), "ros2-mcap", log_data, arm.joint_names)
    meta = path / "metadata.yaml"
    meta.write_text(meta.read_text().replace(f"message_count: {len(log_data)}",
                                             f"message_count: {len(log_data) + 7}"))
    assert _import(path, tmp_path / "d.npz") == 2
    err = capsys.readouterr().err
    assert f"{len(log_data)} messages read on /joint_states, the bag lists " \
        f"{len(log_data) + 7}" in err and err.count("\n") == 1, err


def test_a_joint_named_twice_is_refused(arm, log_data, tmp_path, capsys):
    """The messages list joint2 a second time, with 0 (was: exit 0, joint2's q the 0)."""
    names = arm.joint_names
    path = write_bag(bag_path(tmp_path, "ros2-sqlite3"), "ros2-sqlite3", log_data, names,
                     extra_joint=names[1])
    out = tmp_path / "d.npz"
    assert _import(path, out) == 2
    err = capsys.readouterr().err
    assert f"names joint {names[1]} twice" in err and err.count("\n") == 1, err
    assert not out.exists()


@pytest.mark.parametrize("storage", STORAGES)
def test_nonfinite_values_in_a_bag_are_refused_or_dropped(storage, arm, log_data, tmp_path,
                                                          capsys):
    """NaN in a position, inf in an effort: refused naming the topic, the message's time
    and the joint (was scipy's 30-line traceback); --drop-nonfinite leaves those two
    messages out and counts them. A velocity that is NaN in every message is not logged:
    qd then comes from q."""
    bad = {(40, "position", 1): np.nan, (90, "effort", 2): np.inf}
    path = write_bag(bag_path(tmp_path, storage), storage, log_data, arm.joint_names,
                     overrides=bad)
    out = tmp_path / "d.npz"
    assert _import(path, out) == 2
    err = capsys.readouterr().err
    stamp = 100.0 + log_data.t[40]
    assert (f"nan in position of joint {arm.joint_names[1]} in the message on /joint_states "
            f"at {stamp:.3f}") in err and err.count("\n") == 1, err
    assert not out.exists()
    assert _import(path, out, "--drop-nonfinite") == 0
    dropped = Dataset.load(out)
    assert dropped.metadata["import"]["counts"]["nonfinite"] == 2
    assert np.all(np.isfinite(dropped.q)) and np.all(np.isfinite(dropped.tau_m))

    no_qd = {(i, "velocity", j): np.nan for i in range(len(log_data)) for j in range(3)}
    path = write_bag(bag_path(tmp_path, storage, "noqd"), storage, log_data,
                     arm.joint_names, overrides=no_qd)
    log = read_bag(path, "/joint_states", arm.joint_names)
    assert log.qd is None and log.q.shape == (len(log_data), 3)


def test_cli_imports_a_bag_with_the_urdf_order(arm, log_data, tmp_path, capsys):
    """Without --joints the URDF's (here the preset's) joint names, in its order."""
    path = write_bag(tmp_path / "bag", "ros2-sqlite3", log_data, arm.joint_names,
                     order=[2, 1, 0], jitter=0.001)
    out = tmp_path / "d.npz"
    assert main(["data", "import", str(path), "--topic", "/joint_states", "--urdf", "robot-a",
                 "--rate", "100", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "600 samples" in printed or "599 samples" in printed
    data = Dataset.load(out)
    assert data.metadata["import"]["joints"] == arm.joint_names
    assert data.metadata["robot"] == "robot-a"
    assert np.max(np.abs(data.q - log_data.q[: len(data)])) < 0.02
    import json

    model = tmp_path / "model"  # the model folder says how its data were made
    assert main(["train", str(out), "--model", "penn", "--epochs", "1", "--out",
                 str(model)]) == 0
    config = json.loads((model / "config.json").read_text())
    assert config["data"]["import"]["joints"] == arm.joint_names
    # no low-pass unless asked for: the record and the import say so
    assert config["data"]["import"]["filter"]["cutoff_hz"] == {"q": None, "qd": None,
                                                               "tau": None}
    assert "low-pass: none (the default)" in printed


def test_info_diagnoses_what_training_will_meet(arm, tmp_path, capsys):
    """A log without holds and with noisy qdd: the warnings name the static thresholds
    that would give TS-PENN enough poses and the noisy joints; the PNG is written."""
    refs = sim.random_trajectories(arm, 3, 5.0, "sinusoid", seed=2)
    noisy = sim.simulate(arm, refs, 5.0, rate=100.0, seed=2,
                         noise=sim.Noise(qdd=2.0))
    path = noisy.save(tmp_path / "n.npz")
    png = tmp_path / "n.png"
    assert main(["data", "info", str(path), "--robot", "robot-a", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "static samples" in out and "TS-PENN needs about 143" in out
    assert "is noisy (estimated noise > 20 %" in out
    assert png.stat().st_size > 10_000
    from penndyn.data import diagnose, qdd_noise

    report = diagnose(noisy, arm.lower_limits, arm.upper_limits)
    clean = sim.simulate(arm, refs, 5.0, rate=100.0, seed=2)
    noise = qdd_noise(noisy)
    rms = np.sqrt(np.mean(noisy.qdd**2, axis=0))
    assert np.all((0.8 < noise * rms / 2.0) & (noise * rms / 2.0 < 1.2))  # the 2.0 added
    assert np.all(qdd_noise(clean) < 0.05)
    assert report["joints"][0]["lower"] == arm.lower_limits[0]
    assert 0 < report["joints"][0]["coverage"] <= 1


def test_noise_study_quick(tmp_path, capsys):
    """The study's quick mode: every level and filter fitted, scored against the ground
    truth, journaled; a rerun refits nothing and gives the same table."""
    out = tmp_path / "noise"
    assert main(["reproduce", "noise", "--quick", "--out", str(out)]) == 0
    first = capsys.readouterr().out
    assert "quick mode" in first and "| 0.0001 | 0.002 | low-pass |" in first
    import json

    payload = json.loads((out / "noise.json").read_text())
    assert len(payload["rows"]) == 4
    for row in payload["rows"]:
        assert set(row["models"]) == {"PENN", "TS-PENN"}
        assert all(m["mae"]["g"] > 0 for m in row["models"].values())
    assert (out / "noise.png").stat().st_size > 10_000
    lines = (out / "noise.jsonl").read_text().count("\n")
    assert main(["reproduce", "noise", "--quick", "--out", str(out)]) == 0
    assert capsys.readouterr().out == first  # resumed from the journal: nothing refitted
    assert (out / "noise.jsonl").read_text().count("\n") == lines
    assert main(["reproduce", "noise", "--quick", "--report-only", "--out", str(out)]) == 0
    assert capsys.readouterr().out == first


def test_a_jittered_csv_is_resampled_like_a_bag(arm, log_data, tmp_path, capsys):
    """A CSV log with jittered time stamps and no qd/qdd: refused as before without
    --resample; with it, on the 100 Hz grid, filtered, and close to the simulation."""
    rng = np.random.default_rng(5)
    t = log_data.t + rng.uniform(-0.002, 0.002, len(log_data))
    rows = ["t,q1,q2,q3,tau1,tau2,tau3"] + [
        ",".join(repr(float(v)) for v in (t[i], *log_data.q[i], *log_data.tau_m[i]))
        for i in range(len(log_data))]
    path = tmp_path / "log.csv"
    path.write_text("\n".join(rows) + "\n")
    out = tmp_path / "d.npz"
    args = ["data", "import", str(path), "--robot-dof", "3", "--out", str(out)]
    assert main(args) == 2 and "uniform sampling" in capsys.readouterr().err
    assert main([*args, "--resample", "--rate", "100", "--cutoff", "q=auto"]) == 0
    assert "low-pass: q at 10 Hz" in capsys.readouterr().out
    data = Dataset.load(out)
    assert data.metadata["import"]["storage"] == "csv"
    assert data.metadata["import"]["filter"]["cutoff_hz"] == {"q": 10.0, "qd": None,
                                                              "tau": None}
    assert main([*args, "--resample", "--no-filter", "--cutoff", "q=auto"]) == 2
    assert "disagree" in capsys.readouterr().err
    truth = np.stack([np.interp(data.t, log_data.t, log_data.q[:, j]) for j in range(3)], 1)
    inner = slice(20, -20)
    assert np.max(np.abs(data.q[inner] - truth[inner])) < 0.02


def test_info_counts_the_poses_the_static_samples_are_at():
    """Three holds of 50 samples each, at three poses (one of them visited twice): the
    static samples are 200, their distinct poses 3."""
    from penndyn.data import Dataset, diagnose

    poses = np.array([[0.1, -0.2], [0.5, 0.3], [-0.4, 0.8], [0.1, -0.2]])
    q = np.repeat(poses, 50, axis=0)
    zeros = np.zeros_like(q)
    data = Dataset(t=np.arange(len(q)) / 100.0, q=q, qd=zeros, qdd=zeros,
                   tau_m=np.ones_like(q))
    report = diagnose(data, np.full(2, -3.0), np.full(2, 3.0))
    assert report["static"]["samples"] == 200 and report["static"]["poses"] == 3
