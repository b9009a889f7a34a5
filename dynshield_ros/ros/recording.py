"""MCAP recordings of episodes, in the layout rosbag2 (Jazzy) writes, and a reader that survives crashes.

Layout (DESIGN §7), so that `ros2 bag info/play`, Foxglove and rosbags open the files:
- profile `ros2`; one schema per message type, encoding `ros2msg`, holding the type's .msg text
  followed by every dependency as `====…` (80) / `MSG: pkg/Type` / text, recursively and
  deduplicated, in the order rosbag2's LocalMessageDefinitionSource produces;
- message encoding `cdr` (bytes of `rclpy.serialization.serialize_message`), log and publish time
  = sim time in ns; channel metadata `offered_qos_profiles` (rosbag2 metadata version 9 YAML) and
  `topic_type_hash`;
- chunked, with message, chunk and metadata indexes and statistics;
- metadata records `dynshield` (run: method, env, seed, episode, step_start, config as JSON; written
  when the episode begins), `dynshield.episode` (step_end, events, summary; written when it ends)
  and `rosbag2` (`serialized_metadata`, the BagMetadata YAML rosbag2 stores at close, and
  `ROS_DISTRO`).

Crash safety: an episode is written to `NAME.mcap.tmp` and renamed to `NAME.mcap` when it ends, so a
crash loses at most the episode in progress and never touches finished files. The reader scans
records linearly instead of trusting the summary, so a truncated file (a `.tmp` left by a crash, a
copy cut short) yields every complete message before the cut; a record whose content is damaged
but whose framing is intact is skipped and the rest read (channels it defined come from the
summary section when that passes its CRC). What was lost is reported.
"""
from __future__ import annotations

import dataclasses
import importlib
import json
import os
import re
import stat
import struct
import sys
import warnings
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Self

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.serialization import deserialize_message, serialize_message

from . import qos

ROS_DISTRO = "jazzy"
ROSBAG2_METADATA_VERSION = 9
"""rosbag2 metadata version of Jazzy: QoS policies serialised as names, not numbers."""
RUN_METADATA = "dynshield"
EPISODE_METADATA = "dynshield.episode"
EVENTS_TOPIC = "/episode/events"
CLOCK_TOPIC = "/clock"
MCAP_MAGIC = b"\x89MCAP0\r\n"

_DEFAULT_QOS = QoSProfile(depth=10)

# DESIGN §3: the QoS each topic is offered with. Types are not fixed here: a recording takes the type
# of whatever message is written (e.g. /cmd_vel may be TwistStamped by parameter).
TOPIC_QOS: dict[str, QoSProfile] = {
    "/scan": qos.SENSOR_QOS,
    "/odom": qos.ODOM_QOS,
    "/goal_pose": qos.GOAL_QOS,
    "/task/cmd_vel": qos.CMD_QOS,
    "/shield/weights": qos.CMD_QOS,
    "/cmd_vel": qos.CMD_QOS,
    EVENTS_TOPIC: qos.EVENTS_QOS,
}


class RecordingError(Exception):
    """A recording cannot be opened at all (missing, not MCAP) or is used wrongly."""


class RecordingDamagedWarning(UserWarning):
    """A recording is truncated or corrupt; the message says what could be read."""


# ---------------------------------------------------------------------------------------------
# Message types and their definitions
# ---------------------------------------------------------------------------------------------

def type_name(msg_or_cls: Any) -> str:
    """'pkg/msg/Type' of a ROS message instance or class; TypeError for anything else."""
    cls = msg_or_cls if isinstance(msg_or_cls, type) else type(msg_or_cls)
    parts = cls.__module__.split(".")
    if len(parts) < 2 or not hasattr(cls, "get_fields_and_field_types"):
        raise TypeError(f"{cls.__module__}.{cls.__qualname__} is not a ROS message class "
                        f"(expected e.g. sensor_msgs.msg.LaserScan)")
    return f"{parts[0]}/{parts[1]}/{cls.__name__}"


_CLASSES: dict[str, type] = {}


def message_class(name: str) -> type:
    """The Python class of 'pkg/msg/Type' (or 'pkg/Type'); RecordingError if it is not installed."""
    if name not in _CLASSES:
        parts = name.split("/")
        if len(parts) == 2:
            parts = [parts[0], "msg", parts[1]]
        if len(parts) != 3:
            raise RecordingError(f"message type {name!r}: expected 'pkg/msg/Type'")
        try:
            _CLASSES[name] = getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
        except (ImportError, AttributeError) as exc:
            raise RecordingError(f"message type {name!r} is not installed ({exc})") from None
    return _CLASSES[name]


def _share_dirs(package: str) -> list[str]:
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    return [os.path.join(p, "share", package) for p in prefixes]


def _interface_file(package: str, namespace: str, name: str, ext: str) -> str | None:
    for d in _share_dirs(package):
        path = os.path.join(d, namespace, name + ext)
        if os.path.isfile(path):
            return path
    return None


# rosbag2's dependency scan of a .msg text (rosbag2_cpp LocalMessageDefinitionSource): the first
# word of each line that is not a primitive, resolved against the file's package, as a sorted set.
_MSG_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
                         "uint16", "int32", "uint32", "int64", "uint64", "string", "wstring"})
# rosidl's Python field types -> .msg types, for a type whose .msg file is not installed.
_IDL_TO_MSG = {"boolean": "bool", "octet": "byte", "float": "float32", "double": "float64",
               "char": "char", "string": "string", "wstring": "wstring"}


def _msg_dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for m in _MSG_FIELD_TYPE.finditer(text):
        t = m.group(1)
        if t in _PRIMITIVES:
            continue
        deps.add(t if "/" in t else f"{package}/{t}")
    return sorted(deps)


def _msg_from_class(cls: type) -> str:
    """A .msg text equivalent to the fields of `cls` (constants and comments are not available)."""
    lines = []
    for fname, ftype in cls.get_fields_and_field_types().items():
        suffix = ""
        m = re.fullmatch(r"sequence<(.+?)(?:, (\d+))?>", ftype)
        if m:
            ftype, suffix = m.group(1), f"[<={m.group(2)}]" if m.group(2) else "[]"
        m = re.fullmatch(r"(.+)\[(\d+)\]", ftype)
        if m:
            ftype, suffix = m.group(1), f"[{m.group(2)}]"
        m = re.fullmatch(r"(w?string)<(\d+)>", ftype)
        if m:
            ftype = f"{m.group(1)}<={m.group(2)}"
        lines.append(f"{_IDL_TO_MSG.get(ftype, ftype)}{suffix} {fname}")
    return "\n".join(lines) + "\n"


def _msg_text(name: str) -> str:
    """The .msg text of 'pkg/Type' or 'pkg/msg/Type' as installed, else derived from its class."""
    parts = name.split("/")
    package, namespace, short = (parts[0], "msg", parts[1]) if len(parts) == 2 else parts
    path = _interface_file(package, namespace, short, ".msg")
    if path is not None:
        with open(path, encoding="utf-8") as f:
            return f.read()
    return _msg_from_class(message_class(f"{package}/{namespace}/{short}"))


_DEFINITIONS: dict[str, str] = {}


def message_definition(name: str) -> str:
    """The `ros2msg` schema text of 'pkg/msg/Type': its .msg, then each dependency (depth first,
    each once) after a line of 80 '=' and 'MSG: pkg/Type' — byte for byte what rosbag2 stores."""
    if name in _DEFINITIONS:
        return _DEFINITIONS[name]
    seen: set[str] = set()

    def append(dep: str, depth: int) -> str:
        if depth <= 0:
            raise RecordingError(f"message definition of {name!r}: dependencies nest too deep")
        text = _msg_text(dep)
        for sub in _msg_dependencies(text, dep.split("/")[0]):
            if sub not in seen:
                seen.add(sub)
                text += "\n" + "=" * 80 + "\n" + f"MSG: {sub}\n" + append(sub, depth - 1)
        return text

    _DEFINITIONS[name] = append(name, 50)
    return _DEFINITIONS[name]


def type_hash(name: str) -> str:
    """The RIHS01 type description hash of 'pkg/msg/Type' from its installed .json, or ''."""
    package, namespace, short = name.split("/")
    path = _interface_file(package, namespace, short, ".json")
    if path is None:
        return ""
    try:
        with open(path, encoding="utf-8") as f:
            hashes = json.load(f).get("type_hashes", [])
        return next((h["hash_string"] for h in hashes if h.get("type_name") == name), "")
    except (OSError, ValueError, KeyError, TypeError):
        return ""


# ---------------------------------------------------------------------------------------------
# QoS <-> the offered_qos_profiles YAML of rosbag2
# ---------------------------------------------------------------------------------------------

_INFINITE = (9223372036, 854775807)  # RMW_DURATION_INFINITE as {sec, nsec}


def _duration(d: Any) -> tuple[int, int]:
    ns = int(getattr(d, "nanoseconds", 0))
    return _INFINITE if ns <= 0 else divmod(ns, 1_000_000_000)


def qos_to_yaml(profiles: Sequence[QoSProfile]) -> str:
    """rosbag2's (metadata version 9) serialisation of the offered QoS profiles of one topic, as
    yaml-cpp dumps it. Unset durations (0) are written as infinite, as the RMW reports them."""
    out = []
    for p in profiles:
        # 'system_default' is resolved to what the RMW (Fast DDS) offers, as discovery reports it.
        reliability = "reliable" if p.reliability == ReliabilityPolicy.SYSTEM_DEFAULT else p.reliability.short_key
        durability = "volatile" if p.durability == DurabilityPolicy.SYSTEM_DEFAULT else p.durability.short_key
        liveliness = "automatic" if p.liveliness == LivelinessPolicy.SYSTEM_DEFAULT else p.liveliness.short_key
        lines = [f"- history: {p.history.short_key}", f"  depth: {int(p.depth)}",
                 f"  reliability: {reliability}", f"  durability: {durability}"]
        for key, value in (("deadline", p.deadline), ("lifespan", p.lifespan)):
            sec, nsec = _duration(value)
            lines += [f"  {key}:", f"    sec: {sec}", f"    nsec: {nsec}"]
        lines.append(f"  liveliness: {liveliness}")
        sec, nsec = _duration(p.liveliness_lease_duration)
        lines += ["  liveliness_lease_duration:", f"    sec: {sec}", f"    nsec: {nsec}",
                  f"  avoid_ros_namespace_conventions: {'true' if p.avoid_ros_namespace_conventions else 'false'}"]
        out.append("\n".join(lines))
    return "\n".join(out)


def _qos_dicts(profiles: Sequence[QoSProfile]) -> list[dict]:
    import yaml  # noqa: PLC0415

    return yaml.safe_load(qos_to_yaml(profiles)) or []


# Numeric policies of rosbag2 metadata before version 9 (rmw enum values).
_HISTORY = {1: HistoryPolicy.KEEP_LAST, 2: HistoryPolicy.KEEP_ALL}
_RELIABILITY = {1: ReliabilityPolicy.RELIABLE, 2: ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {1: DurabilityPolicy.TRANSIENT_LOCAL, 2: DurabilityPolicy.VOLATILE}


def _policy(enum: Any, numeric: Mapping[int, Any], value: Any, default: Any) -> Any:
    try:
        if isinstance(value, int):
            return numeric.get(value, default)
        if isinstance(value, str):
            return enum.get_from_short_key(value)
    except KeyError:
        pass
    return default


def qos_from_yaml(text: str, default: QoSProfile = _DEFAULT_QOS) -> QoSProfile:
    """The QoS to publish a recorded topic with: reliability and durability of the (first) recorded
    offer, its depth when it is known (> 0), else `default`'s. Accepts names (v9) and numbers."""
    import yaml  # noqa: PLC0415

    try:
        items = yaml.safe_load(text or "") or []
        item = items[0] if isinstance(items, list) and items and isinstance(items[0], dict) else {}
    except yaml.YAMLError:
        item = {}
    if not item:
        return default
    depth = item.get("depth")
    history = _policy(HistoryPolicy, _HISTORY, item.get("history"), default.history)
    if history not in (HistoryPolicy.KEEP_LAST, HistoryPolicy.KEEP_ALL):
        history = default.history
    return QoSProfile(
        history=history,
        depth=depth if isinstance(depth, int) and depth > 0 else default.depth,
        reliability=_policy(ReliabilityPolicy, _RELIABILITY, item.get("reliability"), default.reliability),
        durability=_policy(DurabilityPolicy, _DURABILITY, item.get("durability"), default.durability),
    )


# ---------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------

def _metadata_strings(values: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata is str -> str: strings stay, everything else becomes JSON."""
    out = {}
    for key, value in values.items():
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            value = value.to_dict() if hasattr(value, "to_dict") else dataclasses.asdict(value)
        out[str(key)] = value if isinstance(value, str) else json.dumps(value, sort_keys=True, default=str)
    return out


@dataclass
class _Episode:
    path: str
    tmp_path: str
    file: Any
    writer: Any
    schemas: dict[str, int] = field(default_factory=dict)     # type name -> schema id
    channels: dict[str, tuple[int, str]] = field(default_factory=dict)  # topic -> (id, type name)
    counts: dict[str, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int = 0
    clock_ns: int = -1


class EpisodeRecorder:
    """Writes each episode to its own rosbag2-compatible MCAP file.

        rec = EpisodeRecorder()
        rec.begin_episode("runs/x/episodes/ep_000042.mcap", {"method": "ours", "env": "env1",
                          "seed": 0, "episode": 42, "step_start": 8400, "config": cfg.to_dict()})
        rec.write("/scan", scan_msg, t_ns)          # any ROS message on any topic
        rec.end_episode([{"type": "collision", "step": 8512}], step_end=8512)

    `qos` overrides the offered QoS of topics (default: DESIGN §3, else reliable depth 10).
    `record_clock` also writes /clock (rosgraph_msgs/Clock) whenever the sim time advances.
    `compression`: 'none' (rosbag2's default) or 'zstd'.
    """

    def __init__(self, qos: Mapping[str, QoSProfile] | None = None, *, compression: str = "none",
                 chunk_size: int = 256 * 1024, record_clock: bool = False) -> None:
        from mcap.writer import CompressionType  # noqa: PLC0415

        kinds = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD}
        if compression not in kinds:
            raise ValueError(f"compression={compression!r}: expected one of {sorted(kinds)}")
        self._compression = kinds[compression]
        self._compression_name = "" if compression == "none" else compression
        self._qos = {**TOPIC_QOS, **dict(qos or {})}
        self._chunk_size = int(chunk_size)
        self._record_clock = bool(record_clock)
        self._episode: _Episode | None = None

    @property
    def recording(self) -> bool:
        """True between begin_episode and end_episode."""
        return self._episode is not None

    @property
    def path(self) -> str | None:
        """Final path of the episode being recorded (it is written at path + '.tmp' until it ends)."""
        return self._episode.path if self._episode else None

    def begin_episode(self, path: str | os.PathLike, metadata: Mapping[str, Any] | None = None) -> None:
        """Start a new file for an episode; `metadata` (run info) goes into the `dynshield` record."""
        from mcap.writer import Writer  # noqa: PLC0415

        if self._episode is not None:
            raise RecordingError(f"episode {self._episode.path} is still open; call end_episode first")
        path = os.fspath(path)
        if not path.endswith(".mcap"):
            path += ".mcap"
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        tmp = path + ".tmp"
        f = open(tmp, "wb")  # noqa: SIM115 - closed in end_episode / abort_episode
        writer = Writer(f, chunk_size=self._chunk_size, compression=self._compression)
        writer.start(profile="ros2", library="dynshield_ros")
        self._episode = _Episode(path=path, tmp_path=tmp, file=f, writer=writer)
        if metadata:
            writer.add_metadata(RUN_METADATA, _metadata_strings(metadata))

    def write(self, topic: str, msg: Any, t_ns: int) -> None:
        """Append `msg` on `topic` at sim time `t_ns` (log time = publish time)."""
        ep = self._episode
        if ep is None:
            raise RecordingError(f"write({topic!r}) outside an episode; call begin_episode first")
        t_ns = int(t_ns)
        if t_ns < 0:
            raise ValueError(f"write({topic!r}): t_ns={t_ns}, expected >= 0 (sim time in ns)")
        if self._record_clock and topic != CLOCK_TOPIC and t_ns > ep.clock_ns:
            from builtin_interfaces.msg import Time  # noqa: PLC0415
            from rosgraph_msgs.msg import Clock  # noqa: PLC0415

            ep.clock_ns = t_ns
            sec, nsec = divmod(t_ns, 1_000_000_000)
            self._write(ep, CLOCK_TOPIC, Clock(clock=Time(sec=sec, nanosec=nsec)), t_ns)
        self._write(ep, topic, msg, t_ns)

    def _write(self, ep: _Episode, topic: str, msg: Any, t_ns: int) -> None:
        name = type_name(msg)
        if topic not in ep.channels:
            ep.channels[topic] = (self._add_channel(ep, topic, name), name)
        channel_id, channel_type = ep.channels[topic]
        if channel_type != name:
            raise TypeError(f"topic {topic!r} is recorded as {channel_type}; got a {name}")
        seq = ep.counts.get(topic, 0)
        ep.writer.add_message(channel_id, log_time=t_ns, publish_time=t_ns,
                              data=serialize_message(msg), sequence=seq & 0xFFFFFFFF)
        ep.counts[topic] = seq + 1
        ep.start_ns = t_ns if ep.start_ns is None else min(ep.start_ns, t_ns)
        ep.end_ns = max(ep.end_ns, t_ns)

    def _add_channel(self, ep: _Episode, topic: str, name: str) -> int:
        if name not in ep.schemas:
            ep.schemas[name] = ep.writer.register_schema(
                name=name, encoding="ros2msg", data=message_definition(name).encode("utf-8"))
        return ep.writer.register_channel(
            topic=topic, message_encoding="cdr", schema_id=ep.schemas[name],
            metadata={"offered_qos_profiles": qos_to_yaml([self._qos.get(topic, _DEFAULT_QOS)]),
                      "topic_type_hash": type_hash(name)})

    def end_episode(self, events: Sequence[Mapping[str, Any]] | None = None, **summary: Any) -> str:
        """Finish the file (summary, indexes, `dynshield.episode` and `rosbag2` records), rename
        it from .tmp to its final name and return that path. `events` (e.g. [{"type": "collision",
        "step": 512}]) and `summary` (e.g. step_end=512, goals=3) go into `dynshield.episode`."""
        ep = self._episode
        if ep is None:
            raise RecordingError("end_episode without begin_episode")
        ep.writer.add_metadata(EPISODE_METADATA, _metadata_strings({"events": list(events or []), **summary}))
        ep.writer.add_metadata("rosbag2", {"serialized_metadata": self._bag_metadata(ep),
                                           "ROS_DISTRO": ROS_DISTRO})
        ep.writer.finish()
        ep.file.flush()
        os.fsync(ep.file.fileno())
        ep.file.close()
        os.replace(ep.tmp_path, ep.path)
        self._episode = None
        return ep.path

    def abort_episode(self, delete: bool = True) -> None:
        """Close the episode's .tmp without finishing it; delete it unless `delete` is False."""
        ep = self._episode
        if ep is None:
            return
        self._episode = None
        ep.file.close()
        if delete:
            os.remove(ep.tmp_path)

    def _bag_metadata(self, ep: _Episode) -> str:
        """The BagMetadata YAML rosbag2 stores in the `rosbag2` record when it closes a file."""
        import yaml  # noqa: PLC0415

        start = ep.start_ns or 0
        duration = ep.end_ns - start if ep.start_ns is not None else 0
        count = sum(ep.counts.values())
        name = os.path.basename(ep.path)
        meta = {
            "version": ROSBAG2_METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": topic, "type": tname, "serialization_format": "cdr",
                                    "offered_qos_profiles": _qos_dicts([self._qos.get(topic, _DEFAULT_QOS)]),
                                    "type_description_hash": type_hash(tname)},
                 "message_count": ep.counts.get(topic, 0)}
                for topic, (_cid, tname) in ep.channels.items()],
            "compression_format": self._compression_name,
            "compression_mode": "",
            "relative_file_paths": [name],
            "files": [{"path": name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": count}],
            "custom_data": {},
            "ros_distro": ROS_DISTRO,
        }
        return yaml.safe_dump(meta, sort_keys=False, default_flow_style=False)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: object) -> None:
        if self._episode is None:
            return
        if exc_type is None:
            self.end_episode()
        else:  # like a crash: keep the .tmp (readable up to its last complete chunk)
            self.abort_episode(delete=False)


# ---------------------------------------------------------------------------------------------
# Reader: a linear record scan that skips damaged records and stops where the framing is lost
# ---------------------------------------------------------------------------------------------

_OPCODES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message",
            0x06: "Chunk", 0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment",
            0x0A: "AttachmentIndex", 0x0B: "Statistics", 0x0C: "Metadata", 0x0D: "MetadataIndex",
            0x0E: "SummaryOffset", 0x0F: "DataEnd"}


class _Damaged(Exception):
    pass


class _UnknownChannel(_Damaged):
    """A message on a channel that no intact record defines: that message alone is lost."""


class _Buf:
    """Little-endian field reader over one record body."""

    def __init__(self, data: memoryview) -> None:
        self.data, self.pos = data, 0

    def take(self, n: int) -> memoryview:
        if self.pos + n > len(self.data):
            raise _Damaged(f"field of {n} bytes runs past the end of its record")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def u16(self) -> int:
        return struct.unpack_from("<H", self.take(2))[0]

    def u32(self) -> int:
        return struct.unpack_from("<I", self.take(4))[0]

    def u64(self) -> int:
        return struct.unpack_from("<Q", self.take(8))[0]

    def string(self) -> str:
        try:
            return str(self.take(self.u32()), "utf-8")
        except UnicodeDecodeError as exc:
            raise _Damaged(f"invalid UTF-8 in a string field ({exc})") from None

    def strmap(self) -> dict[str, str]:
        end = self.u32() + self.pos
        out = {}
        while self.pos < end:
            key = self.string()
            out[key] = self.string()
        return out


@dataclass(frozen=True)
class RawMessage:
    """One recorded message, still serialised."""

    topic: str
    type: str
    data: bytes
    t_ns: int


@dataclass
class TopicInfo:
    name: str
    type: str
    count: int = 0
    offered_qos_profiles: str = ""
    encoding: str = "cdr"


class _Scan:
    """Walks the records of one file in order; `problem` describes the damage it met and what it
    did about it."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = os.fspath(path)
        try:
            if not stat.S_ISREG(os.stat(self.path).st_mode):  # a FIFO would block, /dev/zero never end
                raise RecordingError(f"cannot read recording {self.path}: not a regular file")
            with open(self.path, "rb") as f:
                self.data = memoryview(f.read())
        except OSError as exc:
            raise RecordingError(f"cannot read recording {self.path}: {exc.strerror or exc}") from None
        if bytes(self.data[:8]) != MCAP_MAGIC:
            raise RecordingError(f"{self.path} is not an MCAP file: it starts with "
                                 f"{bytes(self.data[:8])!r}, expected {MCAP_MAGIC!r}")
        self.schemas: dict[int, tuple[str, str]] = {}        # id -> (name, encoding)
        self.channels: dict[int, TopicInfo] = {}
        self.metadata: list[tuple[str, dict[str, str]]] = []
        self.problem: str | None = None
        self.complete = False
        self.stats_count: int | None = None  # message_count of the Statistics record, if any
        self._spare: dict[int, TopicInfo] = {}  # channels of a summary that passed its CRC
        self.lost_messages = 0  # on channels no intact record defines
        self._summary_problem = ""
        self._summary_start: int | None = None  # from an intact-looking footer
        self._summary_trusted = False

    def _split(self, buf: memoryview, pos: int, base: int, where: str
               ) -> Iterator[tuple[int, memoryview, int, str | None]]:
        """(opcode, body, file offset, cut) of each record in buf[pos:]. A record cut short by the
        end of buf raises _Damaged, except a chunk, whose complete messages are still usable: it
        is yielded once more with `cut` describing the damage, and the iteration ends."""
        n = len(buf)
        while pos < n:
            if pos + 9 > n:
                raise _Damaged(f"{where} is cut off at byte {base + n} inside a record header "
                               f"at byte {base + pos}")
            opcode, length = struct.unpack_from("<BQ", buf, pos)
            end = pos + 9 + length
            if opcode not in _OPCODES and opcode < 0x80:
                raise _Damaged(f"unknown record opcode 0x{opcode:02x} at byte {base + pos} of {where}")
            if end > n:
                cut = (f"{where} is cut off at byte {base + n}: the {_OPCODES.get(opcode, '?')} "
                       f"record at byte {base + pos} needs {length} bytes, {n - pos - 9} are there")
                if opcode != 0x06:
                    raise _Damaged(cut)
                yield opcode, buf[pos + 9:], base + pos, cut
                return
            yield opcode, buf[pos + 9:end], base + pos, None
            pos = end

    def events(self, topics: Sequence[str] | None = None) -> Iterator[RawMessage]:
        """Every complete message (filtered by topic) in file order; schemas, channels and metadata
        are collected on the way. A record whose framing (opcode, length) is intact but whose
        content is damaged (a chunk failing its CRC, a metadata record that does not parse, a
        message on a channel lost that way) is skipped and the walk reads on; damage to the
        framing ends it. Either sets `problem`."""
        wanted = set(topics) if topics is not None else None
        skipped, first_skip, stop, in_summary = 0, "", "", False
        self._summary_channels()
        try:
            for opcode, body, offset, cut in self._split(self.data, 8, 0, "the file"):
                if cut is not None:  # the last chunk is cut: keep its complete messages
                    try:
                        yield from self._chunk(body, offset, wanted, whole=False)
                    except (_Damaged, struct.error, ValueError):
                        pass
                    raise _Damaged(cut)
                if opcode == 0x02:
                    self._footer(offset, len(body), check_count=not (skipped or self.lost_messages))
                    self.complete = True
                    return
                in_summary = in_summary or opcode == 0x0F or (self._summary_start is not None
                                                              and offset >= self._summary_start)
                if in_summary and (opcode in (0x03, 0x04) or (opcode == 0x0B and not self._summary_trusted)):
                    continue  # the summary's copies: _spare holds them where they can be trusted
                try:
                    if opcode == 0x06:
                        yield from self._chunk(body, offset, wanted, whole=True)
                    else:
                        msg = self._record_or_lose(opcode, body, offset, wanted)
                        if msg is not None:
                            yield msg
                except (_Damaged, struct.error, ValueError) as exc:
                    skipped += 1
                    first_skip = first_skip or (f"the {_OPCODES.get(opcode, '?')} record at byte {offset} "
                                                f"is damaged ({exc}): skipped it and read on")
            raise _Damaged(f"the file ends at byte {len(self.data)} without a footer")
        except _Damaged as exc:
            stop = f"{exc}: read the messages before it"
        except (struct.error, ValueError) as exc:
            stop = f"corrupt record ({exc}): read the messages before it"
        finally:
            if skipped > 1:
                first_skip += f" ({skipped - 1} more damaged records skipped)"
            lost = (f"{self.lost_messages} messages on channels that no intact record defines were skipped"
                    if self.lost_messages else "")
            found = "; then ".join(part for part in (self._summary_problem, first_skip, lost, stop) if part)
            if found and self.stats_count is not None:
                read = sum(t.count for t in self.channels.values())
                found += f" ({read} of the {self.stats_count} messages the statistics count were read)"
            if found:
                self.problem = f"{self.problem}; {found}" if self.problem else f"{self.path}: {found}"

    def _summary_channels(self) -> None:
        """Schemas and channels of the summary section, kept aside (`_spare`) for messages whose
        channel no intact record of the data section defines (a damaged chunk held it). Only a
        summary that passes the footer's CRC (or has none) is used; the data section's definitions
        always win: the walk ignores the summary's schemas and channels, and its statistics unless
        they are trusted."""
        foot = len(self.data) - len(MCAP_MAGIC) - 29  # a footer record: opcode, length 20, 20 bytes
        if foot <= 8 or bytes(self.data[-len(MCAP_MAGIC):]) != MCAP_MAGIC or self.data[foot] != 0x02:
            return
        summary_start, _offsets, crc = struct.unpack_from("<QQI", self.data, foot + 9)
        if not 8 < summary_start < foot:
            return
        self._summary_start = summary_start
        if crc != 0 and zlib.crc32(self.data[summary_start:foot + 9 + 16]) != crc:
            self._summary_problem = "the summary section fails its CRC (not used here; other readers may misread the file)"
            return
        self._summary_trusted = True  # its CRC passes, or it has none (CRC 0: allowed by the format)
        mine = self.schemas, self.channels
        self.schemas, self.channels = {}, {}
        try:
            for opcode, body, offset, _cut in self._split(self.data[:foot], summary_start, 0, "the summary"):
                if opcode in (0x03, 0x04):
                    self._record(opcode, body, offset, None)
        except (_Damaged, struct.error, ValueError):
            self.schemas, self.channels = {}, {}
        finally:
            self._spare = self.channels
            self.schemas, self.channels = mine

    def _footer(self, offset: int, length: int, check_count: bool = True) -> None:
        """A Footer ends the file: it must be followed by the closing magic and nothing else, and
        (`check_count`: no record was skipped) the messages read must be as many as the Statistics
        record counts."""
        end = offset + 9 + length
        if end + len(MCAP_MAGIC) != len(self.data) or bytes(self.data[end:]) != MCAP_MAGIC:
            raise _Damaged(f"a footer record at byte {offset} is not followed by the closing magic "
                           f"at the end of the file ({len(self.data)} bytes)")
        read = sum(t.count for t in self.channels.values())
        if check_count and self.stats_count is not None and read != self.stats_count:
            raise _Damaged(f"{read} messages could be read, the file's statistics count {self.stats_count}")

    def _add_channel(self, cid: int, info: TopicInfo) -> TopicInfo:
        for other in self.channels.values():
            if other.name == info.name and other.type != info.type:
                raise RecordingError(f"{self.path}: topic {info.name!r} is recorded with two types, "
                                     f"{other.type!r} and {info.type!r}: expected one type per topic")
        self.channels[cid] = info
        return info

    def _record_or_lose(self, opcode: int, body: memoryview, offset: int, wanted: set | None) -> RawMessage | None:
        """_record, except that a message on a channel no intact record defines is counted in
        lost_messages and read as nothing: it costs only itself."""
        try:
            return self._record(opcode, body, offset, wanted)
        except _UnknownChannel:
            self.lost_messages += 1
            return None

    def _record(self, opcode: int, body: memoryview, offset: int, wanted: set | None) -> RawMessage | None:
        b = _Buf(body)
        if opcode == 0x03:
            sid, name, enc = b.u16(), b.string(), b.string()
            self.schemas.setdefault(sid, (name, enc))
        elif opcode == 0x04:
            cid, sid, topic, enc = b.u16(), b.u16(), b.string(), b.string()
            meta = b.strmap()
            if cid not in self.channels:
                if sid != 0 and sid not in self.schemas:  # schema 0: a channel without a schema
                    raise _Damaged(f"channel {topic!r} at byte {offset} names unknown schema {sid}")
                type_name = self.schemas[sid][0] if sid else ""
                self._add_channel(cid, TopicInfo(topic, type_name, 0, meta.get("offered_qos_profiles", ""), enc))
        elif opcode == 0x05:
            cid, _seq, log_time, _pub = b.u16(), b.u32(), b.u64(), b.u64()
            info = self.channels.get(cid)
            if info is None and cid in self._spare:  # its Channel record was lost; the summary has it
                info = self._add_channel(cid, dataclasses.replace(self._spare[cid], count=0))
            if info is None:
                raise _UnknownChannel(f"message at byte {offset} is on unknown channel {cid}")
            info.count += 1
            if wanted is None or info.name in wanted:
                return RawMessage(info.name, info.type, bytes(body[b.pos:]), log_time)
        elif opcode == 0x0B:
            self.stats_count = b.u64()
        elif opcode == 0x0C:
            name = b.string()
            self.metadata.append((name, b.strmap()))
        return None

    def _chunk(self, body: memoryview, offset: int, wanted: set | None, whole: bool) -> Iterator[RawMessage]:
        b = _Buf(body)
        _start, _end, size, crc = b.u64(), b.u64(), b.u64(), b.u32()
        compression = b.string()
        length = b.u64()
        records = body[b.pos:b.pos + length]
        if whole and len(records) != length:
            raise _Damaged(f"chunk at byte {offset} is shorter than its records claim")
        if compression == "":
            data = records
        elif compression == "zstd":
            import zstandard  # noqa: PLC0415

            try:
                if whole:
                    data = zstandard.ZstdDecompressor().decompress(bytes(records), max_output_size=size)
                else:  # decompress as much of the cut frame as is there
                    data = zstandard.ZstdDecompressor().decompressobj().decompress(bytes(records))
            except zstandard.ZstdError as exc:
                raise _Damaged(f"zstd chunk at byte {offset} does not decompress ({exc})") from None
        elif compression == "lz4":
            import lz4.frame  # noqa: PLC0415

            try:
                if whole:
                    data = lz4.frame.decompress(bytes(records))
                else:  # decompress as much of the cut frame as is there
                    data = lz4.frame.LZ4FrameDecompressor().decompress(bytes(records))
            except RuntimeError as exc:
                raise _Damaged(f"lz4 chunk at byte {offset} does not decompress ({exc})") from None
        else:
            raise _Damaged(f"chunk at byte {offset} uses compression {compression!r}; "
                           "this reader knows '', 'zstd' and 'lz4'")
        data = memoryview(data)
        if whole and crc != 0 and zlib.crc32(data) != crc:
            raise _Damaged(f"chunk at byte {offset} is corrupt (CRC mismatch)")
        for opcode, rec, roff, _cut in self._split(data, 0, offset, f"the chunk at byte {offset}"):
            msg = self._record_or_lose(opcode, rec, roff, wanted)
            if msg is not None:
                yield msg


def _default_problem(text: str) -> None:
    warnings.warn(RecordingDamagedWarning(text), stacklevel=3)


def iter_raw(path: str | os.PathLike, topics: Sequence[str] | None = None,
             on_problem: Callable[[str], None] | None = None) -> Iterator[RawMessage]:
    """Serialised messages of a recording in file order. Of a damaged file it yields what it can
    read (_Scan.events), then calls `on_problem` with a description of the damage and of what was
    read (default: RecordingDamagedWarning)."""
    scan = _Scan(path)
    yield from scan.events(topics)
    if scan.problem:
        (on_problem or _default_problem)(scan.problem)


def read_messages(path: str | os.PathLike, topics: Sequence[str] | None = None,
                  on_problem: Callable[[str], None] | None = None) -> Iterator[tuple[str, Any, int]]:
    """(topic, ROS message, t_ns) of each recorded message, in file order; see iter_raw for damage."""
    for raw in iter_raw(path, topics, on_problem):
        yield raw.topic, decode(raw, path), raw.t_ns


def decode(raw: RawMessage, path: str | os.PathLike) -> Any:
    """The ROS message of a recorded CDR payload; RecordingError naming the file, topic and time
    if the payload is not one."""
    cls = message_class(raw.type)
    try:
        return deserialize_message(raw.data, cls)
    except Exception as exc:  # rclpy raises its own RMWError for a bad payload  # noqa: BLE001
        raise RecordingError(f"{os.fspath(path)}: the message on {raw.topic} ({raw.type}) at t={raw.t_ns} ns "
                             f"is not valid CDR ({type(exc).__name__})") from None


def _decode_values(values: Mapping[str, str]) -> dict[str, Any]:
    out = {}
    for key, text in values.items():
        try:
            out[key] = json.loads(text)
        except ValueError:
            out[key] = text
    return out


@dataclass
class RecordingInfo:
    """What `dynshield replay --info` prints: topics, counts, times, run metadata, events."""

    path: str
    topics: dict[str, TopicInfo]
    message_count: int
    start_ns: int
    end_ns: int
    metadata: dict[str, dict[str, str]]
    """Every metadata record by name (later records of a name update earlier ones)."""
    run: dict[str, Any]
    """The `dynshield` record, JSON values decoded (config is a dict)."""
    episode: dict[str, Any]
    """The `dynshield.episode` record (events, step_end, ...), empty if the episode never ended."""
    events: list[dict[str, Any]]
    """The /episode/events messages, JSON decoded, each with its 't_ns'."""
    complete: bool
    problem: str | None

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) * 1e-9


def read_info(path: str | os.PathLike) -> RecordingInfo:
    """Summary of a recording from one pass over its records (damage is reported in `problem`)."""
    scan = _Scan(path)
    start, end, count, events = None, 0, 0, []
    for raw in scan.events():
        count += 1
        start = raw.t_ns if start is None else min(start, raw.t_ns)
        end = max(end, raw.t_ns)
        if raw.topic == EVENTS_TOPIC and raw.type == "std_msgs/msg/String":
            try:
                text = decode(raw, path).data
            except RecordingError as exc:
                scan.problem = scan.problem or str(exc)
                continue
            try:
                event = json.loads(text)
            except ValueError:
                event = text
            events.append({**(event if isinstance(event, dict) else {"event": event}), "t_ns": raw.t_ns})
    metadata: dict[str, dict[str, str]] = {}
    for name, values in scan.metadata:
        metadata.setdefault(name, {}).update(values)
    return RecordingInfo(
        path=scan.path, topics={t.name: t for t in scan.channels.values()}, message_count=count,
        start_ns=start or 0, end_ns=end, metadata=metadata,
        run=_decode_values(metadata.get(RUN_METADATA, {})),
        episode=_decode_values(metadata.get(EPISODE_METADATA, {})),
        events=events, complete=scan.complete and scan.problem is None, problem=scan.problem)
