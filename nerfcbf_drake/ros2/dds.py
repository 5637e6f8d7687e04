"""A ROS 2 participant over DDS without ROS: `cyclonedds` from PyPI, with the bytes made and
read by `rosbags`.

ROS 2's `rmw_cyclonedds_cpp` names a topic `/cmd_vel` `rt/cmd_vel` and a message type
`geometry_msgs/msg/Twist` `geometry_msgs::msg::dds_::Twist_`; `ROS_DOMAIN_ID` is the DDS
domain. Each message type is declared to Cyclone as the IDL struct that mirrors its ROS 2
definition (`idl_type`, generated from `rosbags`' definitions, so discovery and type matching
see the real type), but samples cross as the CDR bytes `rosbags` makes (`wire_type`):
Cyclone's own Python (de)serializer takes tens of ms for a 640x480 image and returns lists,
`rosbags` takes well under a millisecond with numpy buffers (docs/ros2.md has the numbers).

`DdsInterface` binds DDS to one network interface, the loopback `lo` by default, so nothing
leaves the machine unless asked (`interface=""` leaves Cyclone's own configuration:
`CYCLONEDDS_URI`, else every interface).
"""

import os
import time
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple, Type

from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.idl import IdlStruct, make_idl_struct
from cyclonedds.idl import types as idl_types
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from nerfcbf_drake.errors import UserError
from nerfcbf_drake.ros2.messages import TYPESTORE, deserialize, serialize

idl: Any = idl_types  # Its generics (sequence[...], array[...]) are runtime-only to mypy.
LOOPBACK = "lo"
MAX_DOMAIN_ID = 232  # ROS 2's limit (UDP ports of higher domains collide).

_BASE_TYPES: Dict[str, Any] = {
    "bool": bool,
    "byte": idl.uint8,
    "char": idl.uint8,
    "int8": idl.int8,
    "uint8": idl.uint8,
    "int16": idl.int16,
    "uint16": idl.uint16,
    "int32": idl.int32,
    "uint32": idl.uint32,
    "int64": idl.int64,
    "uint64": idl.uint64,
    "float32": idl.float32,
    "float64": idl.float64,
    "string": str,
}


def ros_topic(name: str) -> str:
    """The DDS topic of a ROS 2 topic: `/cmd_vel` and `cmd_vel` are `rt/cmd_vel`."""
    bare = name.strip("/")
    if not bare or any(c.isspace() for c in bare):
        raise UserError(f"ROS 2 topic name {name!r} is empty or has spaces")
    return f"rt/{bare}"


def dds_type_name(msgtype: str) -> str:
    """`geometry_msgs/msg/Twist` -> `geometry_msgs::msg::dds_::Twist_` (rmw_cyclonedds)."""
    package, kind, name = msgtype.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def cyclonedds_config(interface: str) -> str:
    """Cyclone's XML configuration binding DDS to one network interface."""
    return (
        "<CycloneDDS><Domain><General><Interfaces>"
        f'<NetworkInterface name="{interface}"/>'
        "</Interfaces></General></Domain></CycloneDDS>"
    )


def ros_domain_id(environ: Optional[Dict[str, str]] = None) -> int:
    """The DDS domain: `ROS_DOMAIN_ID` (ROS 2's variable), 0 when unset."""
    text = (os.environ if environ is None else environ).get("ROS_DOMAIN_ID", "").strip()
    if not text:
        return 0
    if not text.isdigit() or int(text) > MAX_DOMAIN_ID:
        raise UserError(f"ROS_DOMAIN_ID must be an integer 0..{MAX_DOMAIN_ID}, got {text!r}")
    return int(text)


_IDL_TYPES: Dict[str, Type[IdlStruct]] = {}
_WIRE_TYPES: Dict[str, Type[IdlStruct]] = {}


def _idl_field(node: Tuple[Any, Any]) -> Any:
    kind, arg = node
    if kind.name == "BASE":
        name, bound = arg
        if name == "string" and bound:
            return idl.bounded_str[bound]
        return _BASE_TYPES[name]
    if kind.name == "NAME":
        return idl_type(arg)
    sub, size = arg
    if kind.name == "ARRAY":
        return idl.array[_idl_field(sub), size]
    if kind.name == "SEQUENCE":
        return idl.sequence[_idl_field(sub), size] if size else idl.sequence[_idl_field(sub)]
    raise ValueError(f"unsupported ROS 2 field kind {kind.name}")


def idl_type(msgtype: str) -> Type[IdlStruct]:
    """The Cyclone IDL struct mirroring ROS 2 message type `msgtype` (its own serializer: the
    ROS 2 CDR of the message, as rmw_cyclonedds writes it)."""
    if msgtype not in _IDL_TYPES:
        _, fields = TYPESTORE.fielddefs[msgtype]
        annotations = {name: _idl_field(node) for name, node in fields}
        if not annotations:  # An empty ROS message is a struct of one uint8 in rosidl.
            annotations = {"structure_needs_at_least_one_member": idl.uint8}
        _IDL_TYPES[msgtype] = make_idl_struct(
            msgtype.replace("/", "__"), dds_type_name(msgtype), annotations
        )
    return _IDL_TYPES[msgtype]


@dataclass
class RosSample:
    """One received sample: its message (a `rosbags` message) once decoded, and its CDR."""

    data: bytes
    msgtype: str
    sample_info: Any = None  # Cyclone's SampleInfo (set by the reader).

    def message(self) -> Any:
        return deserialize(self.data, self.msgtype)


def wire_type(msgtype: str) -> Type[IdlStruct]:
    """The type of `msgtype` as declared to DDS (`idl_type`'s structure and name) whose
    samples are CDR bytes: written from `rosbags`' serialize_cdr, read as `RosSample`."""
    if msgtype not in _WIRE_TYPES:
        fields = dict(idl_type(msgtype).__annotations__)
        cls: Any = make_idl_struct(
            "wire__" + msgtype.replace("/", "__"), dds_type_name(msgtype), fields
        )

        def serialize_bytes(self: Any, *args: Any, **kwargs: Any) -> bytes:
            return self.cdr

        def deserialize_bytes(cls: Any, data: bytes, *args: Any, **kwargs: Any) -> RosSample:
            return RosSample(bytes(data), msgtype)

        # DataWriter.write calls sample.serialize() and DataReader.take type.deserialize().
        cls.serialize = serialize_bytes
        cls.deserialize = classmethod(deserialize_bytes)
        _WIRE_TYPES[msgtype] = cls
    return _WIRE_TYPES[msgtype]


def _wire_sample(msgtype: str, cdr: bytes) -> Any:
    sample: Any = object.__new__(wire_type(msgtype))  # Its fields are never read: only `cdr`.
    sample.cdr = cdr
    return sample


def sensor_qos(depth: int = 5) -> Qos:
    """ROS 2's sensor-data profile: best effort, keep the last `depth`, volatile."""
    return Qos(
        Policy.Reliability.BestEffort,
        Policy.History.KeepLast(depth),
        Policy.Durability.Volatile,
    )


def command_qos(depth: int = 10) -> Qos:
    """ROS 2's default profile, for commands and state: reliable, keep the last `depth`."""
    return Qos(
        Policy.Reliability.Reliable(duration(milliseconds=100)),
        Policy.History.KeepLast(depth),
        Policy.Durability.Volatile,
    )


class RosWriter:
    """Writes `rosbags` messages of one type on one ROS 2 topic."""

    def __init__(self, participant: DomainParticipant, topic: str, msgtype: str, qos: Qos):
        self.topic, self.msgtype = topic, msgtype
        self._topic = Topic(participant, ros_topic(topic), wire_type(msgtype), qos=qos)
        self._writer = DataWriter(participant, self._topic, qos=qos)

    def write(self, message: Any) -> None:
        """Publishes one message (its type must be this writer's)."""
        if message.__msgtype__ != self.msgtype:
            raise TypeError(f"{self.topic} carries {self.msgtype}, got {message.__msgtype__}")
        self.write_cdr(serialize(message))

    def write_cdr(self, cdr: bytes) -> None:
        """Publishes a message already serialized (`messages.serialize`)."""
        self._writer.write(_wire_sample(self.msgtype, cdr))

    def matched(self) -> int:
        """How many readers this writer is matched with."""
        return len(self._writer.get_matched_subscriptions())

    def wait_for_readers(self, count: int = 1, timeout_s: float = 5.0) -> bool:
        """Waits until `count` readers matched (discovery); False on timeout."""
        deadline = time.monotonic() + timeout_s
        while self.matched() < count:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)
        return True


class RosReader:
    """Takes the samples that arrived on one ROS 2 topic."""

    def __init__(self, participant: DomainParticipant, topic: str, msgtype: str, qos: Qos):
        self.topic, self.msgtype = topic, msgtype
        self._topic = Topic(participant, ros_topic(topic), wire_type(msgtype), qos=qos)
        self._reader = DataReader(participant, self._topic, qos=qos)
        self._participant = participant
        self._waitset: Optional[WaitSet] = None

    def wait(self, timeout_s: float) -> bool:
        """Blocks until a sample not yet taken is here (True) or `timeout_s` passed (False);
        takes nothing."""
        if self._waitset is None:
            mask = SampleState.NotRead | ViewState.Any | InstanceState.Any
            self._waitset = WaitSet(self._participant)
            self._waitset.attach(ReadCondition(self._reader, mask))
        return self._waitset.wait(duration(seconds=max(0.0, float(timeout_s)))) > 0

    def take(self, n: int = 64) -> List[RosSample]:
        """Up to `n` samples received since the last take, oldest first (not decoded)."""
        return [s for s in self._reader.take(n) if isinstance(s, RosSample)]

    def take_messages(self, n: int = 64) -> List[Any]:
        """`take`, decoded with `rosbags`."""
        return [s.message() for s in self.take(n)]


_DOMAINS: Dict[int, Tuple[str, Optional[Domain]]] = {}


def _bound_domain(domain_id: int, interface: str) -> Optional[Domain]:
    """The process's Domain `domain_id`, made with the configuration binding it to
    `interface` before its first participant (Cyclone allows one configuration per domain
    and process: a later participant shares it; asking for another interface is an error)."""
    if domain_id in _DOMAINS:
        bound, domain = _DOMAINS[domain_id]
        if bound != interface:
            raise UserError(
                f"DDS domain {domain_id} is already bound to interface {bound or 'default'!r} "
                f"in this process, not {interface or 'default'!r}"
            )
        return domain
    domain = Domain(domain_id, cyclonedds_config(interface)) if interface else None
    _DOMAINS[domain_id] = (interface, domain)
    return domain


class DdsInterface:
    """One DDS domain participant, the ROS 2 peer of a process (`RosWriter`s and
    `RosReader`s are made from it).

    Args:
        interface: the network interface DDS binds to (`lo`: this machine only); "" keeps
            Cyclone's own configuration (`CYCLONEDDS_URI`, else every interface).
        domain_id: the DDS domain; None reads `ROS_DOMAIN_ID` (0 when unset).
    """

    def __init__(self, interface: str = LOOPBACK, domain_id: Optional[int] = None) -> None:
        self.interface = interface
        self.domain_id = ros_domain_id() if domain_id is None else int(domain_id)
        if not 0 <= self.domain_id <= MAX_DOMAIN_ID:
            raise UserError(f"DDS domain id must be 0..{MAX_DOMAIN_ID}, got {self.domain_id}")
        self._domain = _bound_domain(self.domain_id, interface)
        self.participant = DomainParticipant(self.domain_id)

    def writer(self, topic: str, msgtype: str, qos: Optional[Qos] = None) -> RosWriter:
        """A writer on ROS 2 `topic` (QoS default: reliable, `command_qos`)."""
        return RosWriter(self.participant, topic, msgtype, qos or command_qos())

    def reader(self, topic: str, msgtype: str, qos: Optional[Qos] = None) -> RosReader:
        """A reader on ROS 2 `topic` (QoS default: reliable, `command_qos`)."""
        return RosReader(self.participant, topic, msgtype, qos or command_qos())
