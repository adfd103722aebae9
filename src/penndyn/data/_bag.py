"""Joint logs of ROS bags (ROS 2 sqlite3 and MCAP, ROS 1) read with ``rosbags``.

A bag holds ``sensor_msgs/JointState`` messages whose joint order is the driver's, not
the URDF's, stamped with jitter, sometimes duplicated or out of order. ``read_bag``
matches joints by name and returns the raw, non-uniform ``JointLog``; ``penndyn.data.
preprocess`` puts it on a uniform grid.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from penndyn.errors import DataError

JOINT_STATE = "sensor_msgs/msg/JointState"
#: Message types a torque topic may have: a JointState (effort matched by name) or an
#: array of one value per joint, in the order of ``joints`` (motor currents, say).
ARRAY_TYPES = ("std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float32MultiArray")
STAMPS = ("header", "bag")
#: What a NaN or inf in a used value gets: the import refused, or that message dropped.
NONFINITE = ("refuse", "drop")
#: A logged value beyond this magnitude is refused: no joint turns 1e9 rad or carries
#: 1e9 N m in any unit a log uses; a bit flipped high in a float's exponent gives one.
IMPLAUSIBLE = 1e9


@dataclass(frozen=True)
class JointLog:
    """Raw samples of named joints: t (s, increasing, not uniform), q (rad), qd (rad/s),
    tau (N m), each (samples, joints); qd and tau may be None (not logged).

    ``tau_t``: when the torque came from its own topic, its time stamps (s); tau then has
    one row per entry of tau_t, else tau is sampled at t. ``counts``: what reading found
    (messages, duplicates, out of order, ...); ``source``: where it came from.
    """

    joints: tuple[str, ...]
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray | None = None
    tau: np.ndarray | None = None
    tau_t: np.ndarray | None = None
    counts: dict[str, int] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict)

    @property
    def dof(self) -> int:
        return len(self.joints)


def bag_storage(path: Path) -> str:
    """``ros1``, ``ros2-mcap`` or ``ros2-sqlite3`` from the path; DataError otherwise."""
    if path.suffix == ".bag":
        return "ros1"
    if path.suffix == ".mcap":
        return "ros2-mcap"
    if path.suffix == ".db3":
        return "ros2-sqlite3"
    if path.is_dir():
        kinds = {p.suffix for p in path.iterdir()}
        if ".mcap" in kinds:
            return "ros2-mcap"
        if ".db3" in kinds:
            return "ros2-sqlite3"
    raise DataError(f"{path}: not a bag of a known storage (a ROS 1 .bag, or a ROS 2 bag "
                    "folder or file with .db3 (sqlite3) or .mcap storage)")


def read_bag(
    path: str | os.PathLike[str],
    topic: str,
    joints: list[str] | tuple[str, ...],
    stamps: str = "header",
    torque_topic: str | None = None,
    nonfinite: str = "refuse",
) -> JointLog:
    """Read ``topic``'s JointState messages of ``joints`` (matched by name) from a bag.

    stamps: ``header`` (the message's header stamp) or ``bag`` (when it was recorded).
    torque_topic: another topic whose values are the motor torques: a JointState (its
    effort, by name) or a Float64/Float32MultiArray (one value per joint, in the order of
    ``joints``; it has no header, so it needs ``stamps="bag"``). Messages that lack one of
    the joints are skipped and counted; a message that repeats the previous stamp is a
    duplicate and dropped; out-of-order messages are sorted and counted.

    A damaged bag is refused (DataError): the storage's own checks first (MCAP's chunk
    and data-section CRCs, where the writer stored them, and its statistics; sqlite3's
    integrity check), then the messages read on each topic against the bag's own count.
    A message that names one of ``joints`` twice is refused. NaN or inf in a value that
    is used: refused, naming the topic, the message's time and the joint, or with
    ``nonfinite="drop"`` that message is left out and counted (``counts["nonfinite"]``).
    A field that is NaN in every message (a driver that does not measure it) is taken as
    not logged.
    """
    from rosbags.highlevel import AnyReader, AnyReaderError  # noqa: PLC0415 (bags only: import time)
    from rosbags.typesys import Stores, get_typestore  # noqa: PLC0415 (bags only: import time)

    source = Path(path)
    if not source.exists():
        raise DataError(f"bag not found: {source}")
    if stamps not in STAMPS:
        raise DataError(f"stamps must be one of {', '.join(STAMPS)}, got {stamps!r}")
    if nonfinite not in NONFINITE:
        raise DataError(f"nonfinite must be one of {', '.join(NONFINITE)}, got {nonfinite!r}")
    joints = tuple(joints)
    if not joints or len(set(joints)) != len(joints):
        raise DataError(f"joints must be distinct names, got {list(joints)}")
    storage = bag_storage(source)
    check_bag(source, storage)
    typestore = get_typestore(Stores.ROS1_NOETIC if storage == "ros1" else Stores.ROS2_HUMBLE)
    try:
        with AnyReader([source], default_typestore=typestore) as reader:
            topics = {name: info.msgtype for name, info in reader.topics.items()}
            _check_topic(source, topics, topic, (JOINT_STATE,), "joint states")
            if torque_topic is not None:
                kind = _check_topic(source, topics, torque_topic, (JOINT_STATE, *ARRAY_TYPES),
                                    "torques")
                if kind != JOINT_STATE and stamps == "header":
                    raise DataError(f"{torque_topic} ({kind}) has no header stamps: use "
                                    "--stamps bag (stamps='bag') with it")
            state = _read_joint_states(reader, topic, joints, stamps, source,
                                       nonfinite=nonfinite)
            tau_t = None
            if torque_topic is not None:
                if topics[torque_topic] == JOINT_STATE:
                    torque = _read_joint_states(reader, torque_topic, joints, stamps, source,
                                                field="effort", nonfinite=nonfinite)
                    tau_ns, tau = torque["ns"], torque["effort"]
                    if tau is None:
                        raise DataError(f"{source}: the messages on {torque_topic} carry no "
                                        f"effort for {', '.join(joints)}")
                else:
                    tau_ns, tau = _read_arrays(reader, torque_topic, joints, source,
                                               nonfinite)
                tau_t = (tau_ns - state["ns"][0]) * 1e-9
                state["counts"]["torque_messages"] = int(tau_ns.size)
            else:
                tau = state["effort"]
    except DataError:
        raise
    except AnyReaderError as exc:
        raise DataError(f"{source}: cannot read the bag ({exc})") from None
    except PermissionError:
        raise
    except Exception as exc:  # whatever a parser meets in damaged bytes  # noqa: BLE001
        raise DataError(f"{source}: the bag is damaged or truncated ({type(exc).__name__}: "
                        f"{_one_line(exc)})") from None
    if tau is None:
        raise DataError(f"{source}: the messages on {topic} carry no effort for "
                        f"{', '.join(joints)}; name the torque topic (--torque-topic)")
    t0 = int(state["ns"][0])
    return JointLog(joints=joints, t=(state["ns"] - t0) * 1e-9, q=state["position"],
                    qd=state["velocity"], tau=tau, tau_t=tau_t, counts=state["counts"],
                    source={"path": str(source), "storage": storage, "topic": topic,
                            "torque_topic": torque_topic, "stamps": stamps,
                            "t0_s": t0 * 1e-9})


def check_bag(source: Path, storage: str) -> None:
    """Refuse a bag that its storage's own checks find damaged (DataError).

    MCAP: every record parsed, chunk and data-section CRCs compared where the writer
    stored them (rosbag2's MCAP plugin does; rosbags' writer stores none), messages
    counted against the summary's statistics. sqlite3: ``PRAGMA integrity_check``,
    read-only. ROS 1 has no checksums; its index is compared with the messages read.
    """
    if storage == "ros2-mcap":
        files = [source] if source.is_file() else sorted(source.glob("*.mcap"))
        for path in files:
            _check_mcap(source, path)
    elif storage == "ros2-sqlite3":
        files = [source] if source.is_file() else sorted(source.glob("*.db3"))
        for path in files:
            _check_sqlite(source, path)


def _check_mcap(source: Path, path: Path) -> None:
    from mcap.records import Message, Statistics  # noqa: PLC0415 (bags only: import time)
    from mcap.stream_reader import StreamReader  # noqa: PLC0415 (bags only: import time)

    messages, stated = 0, None
    try:
        with open(path, "rb") as fh:
            for record in StreamReader(fh, validate_crcs=True).records:
                if isinstance(record, Message):
                    messages += 1
                elif isinstance(record, Statistics):
                    stated = record.message_count
    except PermissionError:
        raise
    except Exception as exc:  # the mcap reader's errors on damaged bytes  # noqa: BLE001
        raise DataError(f"{source}: the bag is damaged ({path.name}: {type(exc).__name__}: "
                        f"{_one_line(exc)})") from None
    if stated is not None and stated != messages:
        raise DataError(f"{source}: the bag is damaged ({path.name}: {messages} messages "
                        f"read, its statistics count {stated})")


def _check_sqlite(source: Path, path: Path) -> None:
    import sqlite3  # noqa: PLC0415 (bags only: import time)

    try:
        with contextlib.closing(sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro",
                                                uri=True)) as db:
            result = [row[0] for row in db.execute("PRAGMA integrity_check").fetchall()]
    except sqlite3.DatabaseError as exc:
        raise DataError(f"{source}: the bag is damaged ({path.name}: {exc})") from None
    if result != ["ok"]:
        raise DataError(f"{source}: the bag is damaged ({path.name}: sqlite3's integrity "
                        f"check says {_one_line(result[0])})")


def _check_count(source: Path, reader, topic: str, read: int) -> None:
    """The messages read on ``topic`` against the bag's own count of them."""
    stated = sum(int(c.msgcount or 0) for c in reader.connections if c.topic == topic)
    if stated and read != stated:
        raise DataError(f"{source}: the bag is damaged or truncated ({read} messages read on "
                        f"{topic}, the bag lists {stated})")


def _one_line(value: object) -> str:
    return " ".join(str(value).split())[:200]


def _check_topic(source, topics: dict[str, str], topic: str, types, what: str) -> str:
    if topic not in topics:
        listing = ", ".join(f"{n} ({t})" for n, t in sorted(topics.items())) or "none"
        raise DataError(f"{source}: no topic {topic!r}; the bag has: {listing}")
    kind = topics[topic]
    if kind not in types:
        raise DataError(f"{source}: {topic} is a {kind}, which has no {what}; "
                        f"use a topic of type {' or '.join(types)}")
    return kind


def _read_joint_states(reader, topic, joints, stamps, source, field=None,
                       nonfinite="refuse") -> dict[str, Any]:
    """Sorted distinct stamps (ns) and per-joint position, velocity, effort of the
    messages that name every joint; a field is None unless every such message has it."""
    connections = [c for c in reader.connections if c.topic == topic]
    fields = ("position", "velocity", "effort") if field is None else (field,)
    times: list[int] = []
    rows: dict[str, list[np.ndarray]] = {f: [] for f in fields}
    present = {f: True for f in fields}
    messages = without = 0
    for connection, bag_ns, raw in reader.messages(connections=connections):
        messages += 1
        msg = reader.deserialize(raw, connection.msgtype)
        names = list(msg.name)
        index = {n: i for i, n in enumerate(names)}
        if any(j not in index for j in joints):
            without += 1
            continue
        stamp = (bag_ns if stamps == "bag"
                 else int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec))
        if len(index) != len(names):
            twice = [j for j in joints if names.count(j) > 1]
            if twice:
                raise DataError(f"{source}: a message on {topic} at {stamp * 1e-9:.9f} s "
                                f"names joint {twice[0]} twice; which value is the joint's "
                                "is not known")
        pick = [index[j] for j in joints]
        times.append(stamp)
        for f in fields:
            values = np.asarray(getattr(msg, f), dtype=np.float64)
            if values.size != len(names):
                present[f] = False
            if present[f]:
                rows[f].append(values[pick])
    _check_count(source, reader, topic, messages)
    if not times:
        if messages == 0:
            raise DataError(f"{source}: {topic} has no messages")
        seen = ", ".join(names)
        lacking = [j for j in joints if j not in index]
        raise DataError(f"{source}: no message on {topic} names joint(s) {', '.join(lacking)}"
                        f" (they name {seen}); give the joints' names as the messages spell "
                        "them (--joints)")
    if stamps == "header" and min(times) <= 0:
        raise DataError(f"{source}: messages on {topic} have zero header stamps; use --stamps "
                        "bag (stamps='bag')")
    ns = np.asarray(times, dtype=np.int64)
    stacked = {f: np.stack(rows[f]) for f in fields if present[f] and rows[f]}
    for f, values in list(stacked.items()):
        if f != "position" and np.isnan(values).all():
            del stacked[f]  # a driver that does not measure this field
    good = np.ones(ns.size, dtype=bool)
    for f, values in stacked.items():
        bad = ~np.isfinite(values)
        if bad.any() and nonfinite == "refuse":
            i, j = np.argwhere(bad)[0]
            raise DataError(f"{source}: {values[i, j]} in {f} of joint {joints[j]} in the "
                            f"message on {topic} at {ns[i] * 1e-9:.9f} s; repair the log, or "
                            "leave such messages out (--drop-nonfinite)")
        good &= ~bad.any(axis=1)
    for f, values in stacked.items():
        huge = np.isfinite(values) & (np.abs(values) > IMPLAUSIBLE)
        if huge.any():
            i, j = np.argwhere(huge)[0]
            raise DataError(f"{source}: {values[i, j]:.3g} in {f} of joint {joints[j]} in "
                            f"the message on {topic} at {ns[i] * 1e-9:.9f} s is over "
                            f"{IMPLAUSIBLE:.0e} in magnitude: a damaged bag?")
    dropped = int((~good).sum())
    if not good.any():
        raise DataError(f"{source}: every message on {topic} has NaN or inf in a value used")
    ns = ns[good]
    order = np.argsort(ns, kind="stable")
    out_of_order = int(np.sum(ns[1:] < np.maximum.accumulate(ns)[:-1]))
    ns = ns[order]
    keep = np.concatenate([[True], np.diff(ns) > 0])
    out: dict[str, Any] = {"ns": ns[keep]}
    for f in ("position", "velocity", "effort"):
        out[f] = stacked[f][good][order][keep] if f in stacked else None
    if field is None and out["position"] is None:
        raise DataError(f"{source}: the messages on {topic} carry no positions for "
                        f"{', '.join(joints)}")
    out["counts"] = {"messages": messages, "used": int(keep.sum()),
                     "without_joints": without, "duplicates": int((~keep).sum()),
                     "out_of_order": out_of_order}
    if dropped:
        out["counts"]["nonfinite"] = dropped
    return out


def _read_arrays(reader, topic, joints, source, nonfinite="refuse"
                 ) -> tuple[np.ndarray, np.ndarray]:
    connections = [c for c in reader.connections if c.topic == topic]
    dof = len(joints)
    times, rows = [], []
    messages = 0
    for connection, bag_ns, raw in reader.messages(connections=connections):
        messages += 1
        values = np.asarray(reader.deserialize(raw, connection.msgtype).data, np.float64)
        if values.size != dof:
            raise DataError(f"{source}: a message on {topic} has {values.size} values; the "
                            f"joints are {dof}")
        if not np.all(np.isfinite(values)):
            if nonfinite == "drop":
                continue
            j = int(np.argmax(~np.isfinite(values)))
            raise DataError(f"{source}: {values[j]} for joint {joints[j]} in the message on "
                            f"{topic} at {bag_ns * 1e-9:.9f} s; repair the log, or leave "
                            "such messages out (--drop-nonfinite)")
        times.append(bag_ns)
        rows.append(values)
    _check_count(source, reader, topic, messages)
    if not times:
        raise DataError(f"{source}: {topic} has no messages"
                        + (" with finite values" if messages else ""))
    ns = np.asarray(times, np.int64)
    order = np.argsort(ns, kind="stable")
    ns = ns[order]
    keep = np.concatenate([[True], np.diff(ns) > 0])
    return ns[keep], np.stack(rows)[order][keep]
