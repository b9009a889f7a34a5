"""MCAP episode recordings: round trip, rosbag2 layout (checked with readers other than the writer),
the .tmp-then-rename protocol and recovery from truncated or corrupt files."""
from __future__ import annotations

import hashlib
import json
import math
import os
import warnings

import pytest

pytest.importorskip("rclpy")
pytest.importorskip("mcap")

from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import PoseStamped, Twist, TwistStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import LaserScan  # noqa: E402
from std_msgs.msg import Float32MultiArray, String  # noqa: E402

from dynshield_ros.ros import recording as rec_mod  # noqa: E402
from dynshield_ros.ros.recording import (  # noqa: E402
    EpisodeRecorder,
    RecordingDamagedWarning,
    RecordingError,
    iter_raw,
    message_definition,
    qos_from_yaml,
    read_info,
    read_messages,
)

DT_NS = 200_000_000
RUN = {"method": "ours", "env": "env1", "seed": 3, "episode": 7, "step_start": 1400,
       "config": {"robot": {"dt_s": 0.2}, "shield": {"horizon": 10}}}


def stamp(t_ns: int) -> Time:
    return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def step_messages(i: int) -> list[tuple[str, object]]:
    """One control tick of every DESIGN §3 topic, with values that identify the tick."""
    t = i * DT_NS
    scan = LaserScan()
    scan.header.stamp, scan.header.frame_id = stamp(t), "laser"
    scan.angle_min, scan.angle_increment = -math.pi, 2 * math.pi / 100
    scan.angle_max = -math.pi + 99 * scan.angle_increment
    scan.range_min, scan.range_max = 0.1, 5.0
    scan.ranges = [1.0 + 0.01 * i + 0.001 * k for k in range(100)]
    odom = Odometry()
    odom.header.stamp, odom.header.frame_id, odom.child_frame_id = stamp(t), "odom", "base_link"
    odom.pose.pose.position.x = 0.1 * i
    odom.pose.covariance[0] = 0.5
    goal = PoseStamped()
    goal.header.stamp = stamp(t)
    goal.pose.position.x, goal.pose.position.y = 3.0, -2.0
    task = Twist()
    task.linear.x, task.angular.z = 0.4, 0.01 * i
    weights = Float32MultiArray(data=[1.0, 2.0, 0.1, 0.2, 0.3, float(i)])
    cmd = Twist()
    cmd.linear.x, cmd.angular.z = 0.3, -0.01 * i
    return [("/scan", scan), ("/odom", odom), ("/goal_pose", goal), ("/task/cmd_vel", task),
            ("/shield/weights", weights), ("/cmd_vel", cmd),
            ("/clock", Clock(clock=stamp(t)))]


def write_episode(path, n_steps: int = 20, **kwargs) -> list[tuple[str, object, int]]:
    written = []
    rec = EpisodeRecorder(**kwargs)
    rec.begin_episode(path, RUN)
    for i in range(n_steps):
        for topic, msg in step_messages(i):
            rec.write(topic, msg, i * DT_NS)
            written.append((topic, msg, i * DT_NS))
        if i == n_steps // 2:
            ev = String(data=json.dumps({"event": "goal_reached", "step": i}))
            rec.write("/episode/events", ev, i * DT_NS)
            written.append(("/episode/events", ev, i * DT_NS))
    final = rec.end_episode([{"event": "collision", "step": n_steps - 1}], step_end=1400 + n_steps)
    assert final == str(path)
    return written


def test_round_trip_every_topic_type_and_timestamp(tmp_path):
    path = tmp_path / "ep.mcap"
    written = write_episode(path)
    read = list(read_messages(path))
    assert len(read) == len(written)
    for (topic, msg, t), (rtopic, rmsg, rt) in zip(written, read):
        assert (rtopic, rt) == (topic, t)
        assert type(rmsg) is type(msg)
        # float32 fields hold float64 values until serialised; compare what went on the wire
        assert serialize_message(rmsg) == serialize_message(msg)
    odom = [m for t, m, _ in read if t == "/odom"]
    assert odom[3].pose.pose.position.x == pytest.approx(0.3) and odom[3].header.stamp.nanosec == 600_000_000
    only = list(read_messages(path, topics=["/cmd_vel", "/scan"]))
    assert [x[0] for x in only] == [w[0] for w in written if w[0] in ("/cmd_vel", "/scan")]


def test_info_lists_topics_counts_duration_metadata_and_events(tmp_path):
    path = tmp_path / "ep.mcap"
    write_episode(path, n_steps=11)
    info = read_info(path)
    assert info.complete and info.problem is None
    assert info.topics["/scan"].type == "sensor_msgs/msg/LaserScan"
    assert info.topics["/shield/weights"].type == "std_msgs/msg/Float32MultiArray"
    assert info.topics["/odom"].count == 11 and info.topics["/episode/events"].count == 1
    assert info.message_count == 11 * 7 + 1
    assert info.duration_s == pytest.approx(2.0)
    assert info.run["method"] == "ours" and info.run["seed"] == 3
    assert info.run["config"] == RUN["config"]
    assert info.episode["step_end"] == 1411
    assert info.episode["events"] == [{"event": "collision", "step": 10}]
    assert info.events == [{"event": "goal_reached", "step": 5, "t_ns": 5 * DT_NS}]
    assert info.metadata["rosbag2"]["ROS_DISTRO"] == "jazzy"


def test_unknown_topics_take_any_type_but_one_type_per_topic(tmp_path):
    path = tmp_path / "any.mcap"
    rec = EpisodeRecorder()
    rec.begin_episode(path)
    diag = DiagnosticArray(status=[DiagnosticStatus(name="shield", message="ok")])
    rec.write("/my/diagnostics", diag, 5)
    stamped = TwistStamped()
    stamped.twist.linear.x = 0.25
    rec.write("/cmd_vel", stamped, 6)  # DESIGN: TwistStamped by parameter
    with pytest.raises(TypeError, match="recorded as geometry_msgs/msg/TwistStamped"):
        rec.write("/cmd_vel", Twist(), 7)
    with pytest.raises(TypeError, match="not a ROS message"):
        rec.write("/x", object(), 8)
    rec.end_episode()
    info = read_info(path)
    assert info.topics["/my/diagnostics"].type == "diagnostic_msgs/msg/DiagnosticArray"
    assert info.topics["/cmd_vel"].type == "geometry_msgs/msg/TwistStamped"
    got = {t: m for t, m, _ in read_messages(path)}
    assert got["/my/diagnostics"] == diag and got["/cmd_vel"] == stamped


def test_schema_text_is_rosbag2_full_definition():
    text = message_definition("nav_msgs/msg/Odometry")
    sections = text.split("\n" + "=" * 80 + "\n")
    share = os.path.join(os.path.dirname(rec_mod._interface_file("nav_msgs", "msg", "Odometry", ".msg")))
    with open(os.path.join(share, "Odometry.msg"), encoding="utf-8") as f:
        assert sections[0] == f.read()
    names = [s.split("\n", 1)[0] for s in sections[1:]]
    assert all(n.startswith("MSG: ") for n in names)
    names = [n[5:] for n in names]
    assert len(names) == len(set(names))  # each dependency once
    assert set(names) == {"std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/PoseWithCovariance",
                          "geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion",
                          "geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist",
                          "geometry_msgs/Vector3"}
    assert "MSG:" not in message_definition("std_msgs/msg/String")


def test_layout_with_mcap_ros2_reader(tmp_path):
    """Summary/index-based reading by the mcap library and CDR decoding by mcap_ros2 from the
    schema text alone (no rclpy), as Foxglove does."""
    pytest.importorskip("mcap_ros2")
    import yaml
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = tmp_path / "ep.mcap"
    written = write_episode(path)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(written)
        assert summary.chunk_indexes and all(ci.message_index_length > 0 for ci in summary.chunk_indexes)
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        schemas = {s.name: s.data.decode() for s in summary.schemas.values()}
        odom = schemas["nav_msgs/msg/Odometry"]
        for dep in ("geometry_msgs/PoseWithCovariance", "std_msgs/Header", "builtin_interfaces/Time"):
            assert f"\n{'=' * 80}\nMSG: {dep}\n" in odom
        channels = {c.topic: c for c in summary.channels.values()}
        scan_qos = yaml.safe_load(channels["/scan"].metadata["offered_qos_profiles"])
        assert scan_qos[0]["reliability"] == "best_effort" and scan_qos[0]["history"] == "keep_last"
        goal_qos = yaml.safe_load(channels["/goal_pose"].metadata["offered_qos_profiles"])
        assert goal_qos[0]["durability"] == "transient_local"
        assert channels["/odom"].metadata["topic_type_hash"].startswith("RIHS01_")
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(meta["dynshield"]["config"]) == RUN["config"]
        bag = yaml.safe_load(meta["rosbag2"]["serialized_metadata"])
        assert bag["version"] == 9 and bag["ros_distro"] == "jazzy" and bag["storage_identifier"] == "mcap"
        assert bag["message_count"] == len(written)
        assert {t["topic_metadata"]["name"]: t["message_count"] for t in bag["topics_with_message_count"]}["/scan"] == 20
        decoded = [(c.topic, m.log_time, d) for _s, c, m, d in reader.iter_decoded_messages(log_time_order=False)]
    assert [(t, lt) for t, lt, _ in decoded] == [(t, lt) for t, _, lt in written]
    by_topic = {}
    for t, _, d in decoded:
        by_topic.setdefault(t, []).append(d)
    assert by_topic["/odom"][4].pose.pose.position.x == pytest.approx(0.4)
    assert by_topic["/odom"][4].header.stamp.nanosec == 800_000_000
    assert list(by_topic["/shield/weights"][3].data) == pytest.approx([1, 2, 0.1, 0.2, 0.3, 3])
    assert by_topic["/scan"][2].ranges[5] == pytest.approx(1.025, abs=1e-6)


def test_layout_with_rosbags_reader(tmp_path):
    """rosbags: an independent pure-Python rosbag2 implementation (own MCAP parser, .msg parser
    and CDR decoder) that opens the file as a rosbag2 storage file."""
    pytest.importorskip("rosbags")
    from pathlib import Path

    from rosbags.highlevel import AnyReader

    path = tmp_path / "ep.mcap"
    written = write_episode(path)
    with AnyReader([Path(path)]) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert conns["/odom"].msgtype == "nav_msgs/msg/Odometry" and conns["/odom"].msgcount == 20
        assert conns["/scan"].ext.offered_qos_profiles[0].reliability.name == "BEST_EFFORT"
        assert reader.message_count == len(written)
        got = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    assert [(t, ts) for t, ts, _ in got] == [(t, ts) for t, _, ts in written]
    cmd = [m for t, _, m in got if t == "/cmd_vel"]
    assert cmd[7].angular.z == pytest.approx(-0.07)


def test_tmp_then_rename_and_a_crash_leaves_finished_episodes_untouched(tmp_path):
    first = tmp_path / "ep_000.mcap"
    write_episode(first, n_steps=5)
    digest = hashlib.sha256(first.read_bytes()).hexdigest()

    second = tmp_path / "ep_001.mcap"
    rec = EpisodeRecorder(chunk_size=4096)
    with pytest.raises(RuntimeError, match="simulated crash"), rec:
        rec.begin_episode(second, RUN)
        assert rec.path == str(second) and os.path.exists(str(second) + ".tmp")
        assert not second.exists()
        for i in range(50):
            for topic, msg in step_messages(i):
                rec.write(topic, msg, i * DT_NS)
        raise RuntimeError("simulated crash")
    assert not second.exists()
    tmp = str(second) + ".tmp"
    assert os.path.exists(tmp)
    assert hashlib.sha256(first.read_bytes()).hexdigest() == digest
    assert read_info(first).complete

    problems = []
    got = list(iter_raw(tmp, on_problem=problems.append))
    assert len(problems) == 1 and "without a footer" in problems[0]
    assert 0 < len(got) < 50 * 7  # all chunks flushed before the crash; the open one is lost
    expected = [(topic, i * DT_NS) for i in range(50) for topic, _ in step_messages(i)]
    assert [(m.topic, m.t_ns) for m in got] == expected[:len(got)]


def test_truncated_file_yields_every_complete_message_before_the_cut(tmp_path):
    path = tmp_path / "ep.mcap"
    write_episode(path, n_steps=40, chunk_size=8192)
    data = path.read_bytes()
    full = [(m.topic, m.t_ns, m.data) for m in iter_raw(path)]
    cut_path = tmp_path / "cut.mcap"
    counts = []
    for cut in range(9, len(data), max(1, len(data) // 400)):
        cut_path.write_bytes(data[:cut])
        problems = []
        got = [(m.topic, m.t_ns, m.data) for m in iter_raw(cut_path, on_problem=problems.append)]
        assert got == full[:len(got)]
        assert len(problems) == 1 and str(cut_path) in problems[0]
        counts.append(len(got))
    assert counts == sorted(counts)
    assert counts[-1] == len(full)  # a cut in the summary section loses no message
    assert len(set(counts)) > len(full) // 4  # recovery works message by message, not chunk by chunk

    cut_path.write_bytes(data[: len(data) // 2])
    with pytest.warns(RecordingDamagedWarning, match="cut off"):
        msgs = list(read_messages(cut_path))
    assert 0 < len(msgs) < len(full)
    info = read_info(cut_path)
    assert not info.complete and "cut off" in info.problem
    assert info.message_count == len(msgs)


def records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, offset, length) of the top-level records of an MCAP file, walked after the magic."""
    out, pos = [], 8
    while pos + 9 <= len(data) - 8:
        length = int.from_bytes(data[pos + 1:pos + 9], "little")
        out.append((data[pos], pos, length))
        pos += 9 + length
    return out


def test_a_corrupt_chunk_is_skipped_and_the_rest_is_read(tmp_path):
    path = tmp_path / "ep.mcap"
    write_episode(path, n_steps=40, chunk_size=8192)
    data = bytearray(path.read_bytes())
    full = [(m.topic, m.t_ns, m.data) for m in iter_raw(path)]
    chunks = [(off, n) for op, off, n in records(data) if op == 0x06]
    assert len(chunks) >= 3
    off, n = chunks[1]
    # a byte of the second chunk, which also defines the channels of the later topics (they are read
    # from the summary section): its CRC no longer matches
    data[off + 9 + n // 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    problems = []
    got = [(m.topic, m.t_ns, m.data) for m in iter_raw(bad, on_problem=problems.append)]
    assert len(problems) == 1 and f"Chunk record at byte {off}" in problems[0] and "CRC" in problems[0]
    assert "skipped it and read on" in problems[0]
    lost = len(full) - len(got)
    assert 0 < lost < len(full) // 2
    first = next(i for i, (a, b) in enumerate(zip(got, full)) if a != b)
    assert got == full[:first] + full[first + lost:]  # exactly one run of messages is missing
    info = read_info(bad)
    assert not info.complete and info.message_count == len(got) and "CRC" in info.problem


def test_a_summary_that_fails_its_crc_is_not_used_and_is_reported(tmp_path):
    path = tmp_path / "ep.mcap"
    write_episode(path, n_steps=10)
    data = bytearray(path.read_bytes())
    full = [(m.topic, m.t_ns, m.data) for m in iter_raw(path)]
    summary_start = int.from_bytes(data[-8 - 20:-8 - 12], "little")
    at = data.index(b"/scan", summary_start)  # the summary's copy of the /scan channel
    data[at + 1] ^= 0x01  # "/rcan"
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    problems = []
    got = [(m.topic, m.t_ns, m.data) for m in iter_raw(bad, on_problem=problems.append)]
    assert got == full  # the data section's own definitions
    assert len(problems) == 1 and "summary section fails its CRC" in problems[0]
    assert not read_info(bad).complete

    # the summary's /scan channel given another id: no phantom channel, the counts stay right
    data = bytearray(path.read_bytes())
    off = next(off for op, off, _n in records(data) if op == 0x04 and off >= summary_start
               and b"/scan" in data[off:off + 40])
    data[off + 10] ^= 0x01  # the high byte of the channel id
    bad.write_bytes(bytes(data))
    info = read_info(bad)
    assert sorted(info.topics) == sorted({t for t, _, _ in full})
    assert info.topics["/scan"].count == sum(t == "/scan" for t, _, _ in full) and "fails its CRC" in info.problem


def test_a_damaged_chunk_and_a_damaged_summary_lose_the_chunk_s_channels(tmp_path):
    path = tmp_path / "ep.mcap"
    write_episode(path, n_steps=40, chunk_size=8192)
    data = bytearray(path.read_bytes())
    full = [(m.topic, m.t_ns) for m in iter_raw(path)]
    off, n = [(off, n) for op, off, n in records(data) if op == 0x06][1]  # it defines the later topics
    data[off + 9 + n // 2] ^= 0xFF
    summary_start = int.from_bytes(data[-8 - 20:-8 - 12], "little")
    data[data.index(b"/scan", summary_start) + 1] ^= 0x01
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    got = [(m.topic, m.t_ns) for m in iter_raw(bad, on_problem=lambda text: None)]
    info = read_info(bad)
    assert set(info.topics) == {"/scan", "/odom"} | {t for t, _ in got}  # none taken from the summary
    assert {t for t, _ in got} <= {"/scan", "/odom", "/episode/events"} and len(got) < len(full) // 2
    assert "fails its CRC" in info.problem and "messages on channels that no intact record defines" in info.problem


def test_a_damaged_chunk_of_a_crashed_file_loses_only_its_own_messages(tmp_path):
    """A .tmp (no summary): the channels the damaged chunk defined are gone, but the messages of
    every channel defined before it are read one by one from the chunks after it."""
    path = tmp_path / "ep.mcap"
    write_episode(path, n_steps=40, chunk_size=8192)
    data = bytearray(path.read_bytes())
    full = [(m.topic, m.t_ns) for m in iter_raw(path)]
    recs = records(data)
    data_end = next(off for op, off, _n in recs if op == 0x0F)  # DataEnd: the summary follows
    (off0, n0), (off1, n1) = [(off, n) for op, off, n in recs if op == 0x06][:2]
    data[off1 + 9 + n1 // 2] ^= 0xFF
    crashed = tmp_path / "ep.mcap.tmp"
    crashed.write_bytes(bytes(data[:data_end]))
    problems = []
    got = [(m.topic, m.t_ns) for m in iter_raw(crashed, on_problem=problems.append)]
    early = {t for t, _ in full[:2]}  # the topics of the first chunk's messages, defined there
    assert early == {"/scan", "/odom"} and len(got) > 2 * 30
    for topic in early:
        in_full = [m for m in full if m[0] == topic]
        assert len([m for m in got if m[0] == topic]) >= len(in_full) - 2  # at most the damaged chunk's
    assert len(problems) == 1 and "skipped it and read on" in problems[0] and "unknown channel" not in problems[0]
    assert "messages on channels that no intact record defines were skipped" in problems[0]


def test_a_corrupt_metadata_record_loses_the_metadata_only(tmp_path):
    path = tmp_path / "ep.mcap"
    write_episode(path, n_steps=10)
    data = bytearray(path.read_bytes())
    full = [(m.topic, m.t_ns, m.data) for m in iter_raw(path)]
    off = next(off for op, off, _n in records(data) if op == 0x0C)  # the run metadata, before the messages
    assert read_info(path).run["method"] == "ours"
    data[off + 9 + 4] ^= 0xFF  # the first byte of its name: no longer UTF-8
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.warns(RecordingDamagedWarning, match=f"Metadata record at byte {off} is damaged"):
        got = [(m.topic, m.t_ns, m.data) for m in iter_raw(bad)]
    assert got == full
    info = read_info(bad)
    assert not info.complete and info.run == {} and info.message_count == len(full)


def test_damaged_framing_stops_with_what_was_read_before_it(tmp_path):
    path = tmp_path / "ep.mcap"
    write_episode(path, n_steps=40, chunk_size=8192)
    data = bytearray(path.read_bytes())
    full = [(m.topic, m.t_ns) for m in iter_raw(path)]
    off = [off for op, off, _n in records(data) if op == 0x06][1]
    data[off] = 0x42  # the second chunk's opcode: no record type, the walk cannot go on
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    problems = []
    got = [(m.topic, m.t_ns) for m in iter_raw(bad, on_problem=problems.append)]
    assert len(problems) == 1 and "unknown record opcode 0x42" in problems[0]
    assert "read the messages before it" in problems[0]
    assert 0 < len(got) < len(full) and got == full[:len(got)]


def test_not_an_mcap_file_or_missing_is_a_clear_error(tmp_path):
    other = tmp_path / "x.mcap"
    other.write_bytes(b"hello, this is not a recording")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        list(read_messages(other))
    with pytest.raises(RecordingError, match="cannot read recording"):
        read_info(tmp_path / "missing.mcap")


def test_recorder_misuse_and_options(tmp_path):
    rec = EpisodeRecorder(record_clock=True, compression="zstd")
    with pytest.raises(RecordingError, match="begin_episode"):
        rec.write("/cmd_vel", Twist(), 0)
    rec.begin_episode(tmp_path / "a")  # .mcap is appended
    with pytest.raises(RecordingError, match="still open"):
        rec.begin_episode(tmp_path / "b.mcap")
    with pytest.raises(ValueError, match="t_ns=-1"):
        rec.write("/cmd_vel", Twist(), -1)
    for i in range(3):
        rec.write("/cmd_vel", Twist(), i * DT_NS)
        rec.write("/task/cmd_vel", Twist(), i * DT_NS)
    assert rec.end_episode() == str(tmp_path / "a.mcap")
    got = [(t, ns) for t, _m, ns in read_messages(tmp_path / "a.mcap")]
    assert got[:3] == [("/clock", 0), ("/cmd_vel", 0), ("/task/cmd_vel", 0)]
    assert sum(t == "/clock" for t, _ in got) == 3
    with pytest.raises(ValueError, match="compression='lz5'"):
        EpisodeRecorder(compression="lz5")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_info(tmp_path / "a.mcap").complete


def test_qos_from_recorded_profiles():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from dynshield_ros.ros.recording import TOPIC_QOS, qos_to_yaml

    goal = qos_from_yaml(qos_to_yaml([TOPIC_QOS["/goal_pose"]]))
    assert goal.durability == DurabilityPolicy.TRANSIENT_LOCAL and goal.depth == 1
    scan = qos_from_yaml(qos_to_yaml([TOPIC_QOS["/scan"]]))
    assert scan.reliability == ReliabilityPolicy.BEST_EFFORT
    # rosbag2 before metadata version 9 (Humble, Iron) wrote numbers; discovery reports depth 0
    old = qos_from_yaml("- history: 3\n  depth: 0\n  reliability: 2\n  durability: 1\n")
    assert old.reliability == ReliabilityPolicy.BEST_EFFORT and old.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert old.depth == 10
    assert qos_from_yaml("").reliability == ReliabilityPolicy.RELIABLE


def _rewrite(src, dst, compression=None, payload=None, extra_channels=()):
    """`src` written again with the mcap library's writer: optionally lz4-compressed, with
    `payload(topic, data)` replacing message bytes, plus (topic, encoding, n) channels without a schema."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        w = Writer(out, compression=compression or CompressionType.ZSTD)
        w.start(profile="ros2", library="test")
        schema_ids, channel_ids = {}, {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema.id not in schema_ids:
                schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                channel_ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                             schema_ids[schema.id], channel.metadata)
            data = payload(channel.topic, msg.data) if payload else msg.data
            w.add_message(channel_ids[channel.id], msg.log_time, data, msg.publish_time)
        for topic, encoding, n in extra_channels:
            cid = w.register_channel(topic, encoding, 0)
            for i in range(n):
                w.add_message(cid, i, json.dumps({"i": i}).encode(), i)
        w.finish()


def test_lz4_and_schemaless_channels_read_fully(tmp_path):
    from mcap.writer import CompressionType

    src, dst = tmp_path / "ep.mcap", tmp_path / "lz4.mcap"
    written = write_episode(src)
    _rewrite(src, dst, compression=CompressionType.LZ4, extra_channels=[("/log", "json", 5)])
    info = read_info(dst)
    assert info.complete and info.problem is None and info.message_count == len(written) + 5
    assert info.topics["/log"].type == "" and info.topics["/log"].encoding == "json"


def test_a_garbage_payload_is_a_clear_error_naming_topic_and_time(tmp_path):
    src, dst = tmp_path / "ep.mcap", tmp_path / "bad.mcap"
    write_episode(src)
    _rewrite(src, dst, payload=lambda topic, data: b"\xff" * 7 if topic in ("/cmd_vel", "/episode/events") else data)
    with pytest.raises(RecordingError, match=r"bad.mcap: the message on /cmd_vel \(geometry_msgs/msg/Twist\) at t=0 ns is not valid CDR"):
        list(read_messages(dst, topics=["/cmd_vel"]))
    info = read_info(dst)  # the summary still reads; the bad event is the problem it reports
    assert not info.complete and "/episode/events" in info.problem and info.events == []


@pytest.mark.parametrize("where", ["first_record_opcode", "trailing_magic"])
def test_damage_that_looks_like_an_early_end_is_not_called_complete(tmp_path, where):
    path = tmp_path / "ep.mcap"
    write_episode(path)
    data = bytearray(path.read_bytes())
    if where == "first_record_opcode":
        data[8] = 0x02  # the header record read as a footer
    else:
        data = data[:-4]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    info = read_info(bad)
    assert not info.complete and info.problem


def test_a_skipped_chunk_is_caught_by_the_statistics(tmp_path):
    path = tmp_path / "ep.mcap"
    write_episode(path)  # one chunk: skipping it leaves a well-formed file without messages
    data = bytearray(path.read_bytes())
    pos = 8  # walk the records after the magic to the first chunk
    while data[pos] != 0x06:
        pos += 9 + int.from_bytes(data[pos + 1:pos + 9], "little")
    data[pos] = 0x07  # the chunk read as a message index: its messages are skipped
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    info = read_info(bad)
    assert not info.complete and "statistics count" in info.problem


def test_two_types_on_one_topic_and_non_files_are_refused(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "dup.mcap"
    with open(path, "wb") as out:
        w = Writer(out)
        w.start(profile="ros2", library="test")
        for i, (name, msg) in enumerate([("geometry_msgs/msg/Twist", Twist()), ("std_msgs/msg/String", String())]):
            sid = w.register_schema(name, "ros2msg", message_definition(name).encode())
            cid = w.register_channel("/cmd_vel", "cdr", sid)
            w.add_message(cid, i, serialize_message(msg), i)
        w.finish()
    with pytest.raises(RecordingError, match="'/cmd_vel' is recorded with two types"):
        read_info(path)
    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    with pytest.raises(RecordingError, match="not a regular file"):
        read_info(fifo)  # would block forever on open()
