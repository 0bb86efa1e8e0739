"""Skeletons streamed as OSC: NI mate (the paper's bridge) and OSCeleton.

Messages understood (addresses with or without the leading ``/``; NI mate's own addresses have
none by default):

- OSCeleton: ``/joint <name:s> <user:i> <x> <y> <z> [<conf>]``; its Quartz Composer mode
  ``/joint/<name>/<user> <x> <y> <z>``; ``/new_user <user>``, ``/new_skel <user>`` and
  ``/lost_user <user>``.
- NI mate "Basic" (and "Basic + orientation", extra values ignored): ``<Joint_Name> <x> <y> <z>``
  per joint, e.g. ``Left_Hand``; with several users the address carries the user number as a
  suffix, ``Left_Hand_2``. A suffix-less address is user 1. With NI mate's "Sync frames"
  preference each frame ends with ``/NI_mate_sync``.

Joint names are matched through :attr:`OscOptions.joint_map` (source name -> stack joint, see
:data:`DEFAULT_JOINT_MAP`) after normalising case and dropping ``_``/``-``/spaces, so
``Left_Hand``, ``left_hand`` and ``LEFTHAND`` are one name. Unknown names are counted and ignored.

Frame assembly, per user: a frame is emitted (a) on ``/NI_mate_sync``; (b) as soon as every joint
this user has sent before has arrived again (the "full set"; on a user's first frame, 15 joints);
(c) when a joint arrives that is already in the pending frame (the next frame has begun); or
(d) when the pending frame is older than one nominal period (``rate_hz``): joints that did not
arrive are NaN, to be filled by the capture service's conditioner.

Units and axes: values are first scaled and offset per axis (``scale``, ``offset``; for a
streamer sending normalised coordinates), then multiplied by the unit (``m``, ``cm``, ``mm``),
then mapped into the stack's convention: ``openni`` (x to the sensor's right, as OpenNI, NiTE,
OSCeleton's real-world output and NI mate report it: x is negated) or ``stack`` (already y up,
x to the sensor's left). Time stamps: the poll time at which a frame's first message was read
(OSC carries no capture time).
"""

from __future__ import annotations

import errno
import logging
import re
import socket
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np
from pythonosc.osc_message import OscMessage
from pythonosc.osc_message import ParseError as OscMessageParseError
from pythonosc.osc_packet import ParseError

from hw.sources.base import RawSkeleton
from puppetry.human import INDEX, JOINTS, NUM_JOINTS

log = logging.getLogger("hw.sources.osc")

#: Source joint names -> stack joints: OSCeleton's names and NI mate's.
DEFAULT_JOINT_MAP: dict[str, str] = {
    **{n: n for n in JOINTS},  # the stack's own names (head, left_hand, ...)
    # OSCeleton
    "l_shoulder": "left_shoulder", "r_shoulder": "right_shoulder",
    "l_elbow": "left_elbow", "r_elbow": "right_elbow",
    "l_hand": "left_hand", "r_hand": "right_hand",
    "l_hip": "left_hip", "r_hip": "right_hip",
    "l_knee": "left_knee", "r_knee": "right_knee",
    "l_foot": "left_foot", "r_foot": "right_foot",
    # NI mate (Left_Shoulder, ...) normalises to the stack names above; its spine joint:
    "spine": "torso",
}

UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}
CONVENTIONS = ("openni", "stack")

_SUFFIX = re.compile(r"^(.*?)[_\-]?(\d+)$")


def _with_slash(datagram: bytes) -> bytes:
    """A message whose address lacks the leading ``/`` (NI mate's default joint addresses),
    rewritten with it, so the OSC parser accepts it. Addresses are NUL-terminated and padded to
    a multiple of 4 bytes, so the address is re-padded rather than prefixed in place."""
    end = datagram.find(b"\0")
    if end <= 0:
        return datagram
    rest = datagram[(end // 4 + 1) * 4 :]
    addr = b"/" + datagram[:end]
    return addr + b"\0" * (4 - len(addr) % 4) + rest


def _messages(datagram: bytes, counter: OscSource, depth: int = 0) -> list[tuple[str, list[Any]]]:
    """(address, arguments) of every message in a datagram, bundles unpacked.

    Bundles are walked here rather than by python-osc's parser so that elements whose address
    lacks the leading ``/`` are accepted inside bundles too. Time tags are ignored: frames are
    stamped on arrival.
    """
    if datagram.startswith(b"#bundle\0"):
        out: list[tuple[str, list[Any]]] = []
        i = 16  # "#bundle\0" + 8-byte time tag
        while i + 4 <= len(datagram) and depth < 8:
            size = int.from_bytes(datagram[i : i + 4], "big", signed=True)
            if size <= 0 or i + 4 + size > len(datagram):
                counter.malformed += 1
                break
            out += _messages(datagram[i + 4 : i + 4 + size], counter, depth + 1)
            i += 4 + size
        return out
    if datagram[:1] != b"/":
        datagram = _with_slash(datagram)
    try:
        msg = OscMessage(datagram)
        return [(msg.address, list(msg.params))]
    except (OscMessageParseError, ParseError, IndexError, ValueError):
        counter.malformed += 1
        return []


def normalise_name(name: str) -> str:
    """Case- and separator-insensitive joint name key."""
    return re.sub(r"[\s_\-]", "", name).lower()


class OscOptions(msgspec.Struct, forbid_unknown_fields=True):
    """Settings of :class:`OscSource` (``[services.<name>.config.osc]``)."""

    host: str = "127.0.0.1"  # "0.0.0.0" to accept a streamer on another machine
    port: int = 7110  # OSCeleton's default; NI mate's is 7000; 0 = any free port
    joint_map: dict[str, str] = {}  # extra/overriding source name -> stack joint entries
    units: str = "m"
    convention: str = "openni"
    scale: list[float] = msgspec.field(default_factory=lambda: [1.0, 1.0, 1.0])
    offset: list[float] = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])
    rate_hz: float = 30.0
    default_conf: float = 1.0  # confidence of joints sent without one

    def __post_init__(self) -> None:
        if self.units not in UNITS:
            raise ValueError(f"osc units must be one of {', '.join(UNITS)}, got {self.units!r}")
        if self.convention not in CONVENTIONS:
            raise ValueError(f"osc convention must be one of {', '.join(CONVENTIONS)}, got {self.convention!r}")
        if len(self.scale) != 3 or len(self.offset) != 3:
            raise ValueError("osc scale and offset need 3 values (x, y, z)")
        bad = {k: v for k, v in self.joint_map.items() if v not in INDEX}
        if bad:
            raise ValueError(f"osc joint_map targets must be stack joints ({', '.join(JOINTS)}); bad: {bad}")
        if self.rate_hz <= 0:
            raise ValueError("osc rate_hz must be positive")


@dataclass
class _Pending:
    t_ns: int
    pos: np.ndarray = field(default_factory=lambda: np.full((NUM_JOINTS, 3), np.nan))
    conf: np.ndarray = field(default_factory=lambda: np.zeros(NUM_JOINTS))
    have: set[int] = field(default_factory=set)


class OscSource:
    """A UDP OSC receiver assembling skeleton frames; see the module docstring."""

    def __init__(self, options: OscOptions | None = None) -> None:
        self.options = options or OscOptions()
        o = self.options
        self.nominal_hz = o.rate_hz
        self.map: dict[str, int] = {normalise_name(k): INDEX[v] for k, v in DEFAULT_JOINT_MAP.items()}
        self.map.update({normalise_name(k): INDEX[v] for k, v in o.joint_map.items()})
        self._unit = UNITS[o.units]
        self._scale = np.asarray(o.scale, dtype=np.float64)
        self._offset = np.asarray(o.offset, dtype=np.float64)
        self._sign = np.array([-1.0, 1.0, 1.0]) if o.convention == "openni" else np.ones(3)
        self.sock: socket.socket | None = None
        self.port = o.port
        self.name = f"osc:{o.host}:{o.port}"
        self._pending: dict[int, _Pending] = {}
        self._expected: dict[int, set[int]] = {}  # joints each user sent in earlier frames
        self._out: list[RawSkeleton] = []
        self.users: set[int] = set()  # announced or seen, not lost
        self.unknown_names: dict[str, int] = {}
        self.malformed = 0
        self.messages = 0

    # -- socket --------------------------------------------------------------------------------

    def open(self) -> None:
        """Bind the UDP socket (non-blocking)."""
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        try:
            s.bind((self.options.host, self.options.port))
        except OSError as exc:
            s.close()
            hint = " (another program, e.g. a second capture, already listens there)" if exc.errno == errno.EADDRINUSE else ""
            raise OSError(exc.errno, f"osc source: cannot listen on {self.options.host}:{self.options.port}: {exc.strerror}{hint}") from None
        s.setblocking(False)
        self.sock = s
        self.port = s.getsockname()[1]
        self.name = f"osc:{self.options.host}:{self.port}"
        log.info("listening for OSC skeletons on udp %s:%d", self.options.host, self.port)

    def close(self) -> None:
        """Close the socket."""
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def due_ns(self) -> int | None:
        return None

    @property
    def finished(self) -> bool:
        return False

    # -- receiving -----------------------------------------------------------------------------

    def poll(self, now_ns: int) -> list[RawSkeleton]:
        """Read every waiting datagram; return the frames completed by them or by time."""
        if self.sock is not None:
            for _ in range(100_000):
                try:
                    data = self.sock.recv(65536)
                except (BlockingIOError, InterruptedError):
                    break
                self.feed(data, now_ns)
        self.expire(now_ns)
        out, self._out = self._out, []
        return out

    def feed(self, datagram: bytes, now_ns: int) -> None:
        """Parse one datagram (a message or a bundle) received at ``now_ns``."""
        for address, params in _messages(datagram, self):
            self.messages += 1
            self.handle(address, params, now_ns)

    def handle(self, address: str, args: list[Any], now_ns: int) -> None:
        """One OSC message."""
        addr = address.lstrip("/")
        try:
            if addr == "joint":
                name, user = str(args[0]), int(args[1])
                xyz = [float(a) for a in args[2:5]]
                conf = float(args[5]) if len(args) > 5 else self.options.default_conf
                self._joint(user, name, xyz, conf, now_ns)
            elif addr.startswith("joint/"):
                parts = addr.split("/")
                if len(parts) != 3:
                    raise ValueError(addr)
                self._joint(int(parts[2]), parts[1], [float(a) for a in args[:3]], self.options.default_conf, now_ns)
            elif addr in ("new_user", "new_skel"):
                self.users.add(int(args[0]))
            elif addr == "lost_user":
                self._lost(int(args[0]), now_ns)
            elif addr.lower() == "ni_mate_sync":
                self.flush(now_ns)
            else:
                self._nimate(addr, args, now_ns)
        except (IndexError, ValueError, TypeError):
            self.malformed += 1

    def _nimate(self, addr: str, args: list[Any], now_ns: int) -> None:
        key = normalise_name(addr)
        user = 1
        if key not in self.map:
            m = _SUFFIX.match(addr)
            if m and normalise_name(m.group(1)) in self.map:
                key, user = normalise_name(m.group(1)), int(m.group(2))
        if key not in self.map:
            self.unknown_names[addr] = self.unknown_names.get(addr, 0) + 1
            return
        if len(args) < 3:
            raise ValueError(addr)
        self._joint(user, key, [float(a) for a in args[:3]], self.options.default_conf, now_ns)

    def _to_stack(self, xyz: list[float]) -> np.ndarray:
        v = (np.asarray(xyz, dtype=np.float64) * self._scale + self._offset) * self._unit
        return v * self._sign

    def _joint(self, user: int, name: str, xyz: list[float], conf: float, now_ns: int) -> None:
        j = self.map.get(normalise_name(name))
        if j is None:
            self.unknown_names[name] = self.unknown_names.get(name, 0) + 1
            return
        if not 0 <= user <= 255:
            raise ValueError(f"user {user}")
        self.users.add(user)
        p = self._pending.get(user)
        if p is not None and j in p.have:
            self._emit(user)  # the same joint again: the next frame has begun
            p = None
        if p is None:
            p = self._pending[user] = _Pending(now_ns)
        v = self._to_stack(xyz)
        if np.all(np.isfinite(v)) and np.isfinite(conf) and conf > 0:
            p.pos[j] = v
            p.conf[j] = min(1.0, conf)
        p.have.add(j)
        expected = self._expected.get(user) or set(range(NUM_JOINTS))
        if expected <= p.have:
            self._emit(user)

    def _emit(self, user: int) -> None:
        p = self._pending.pop(user, None)
        if p is None or not p.have:
            return
        # The full set of a user: every joint it sent in the frames emitted so far.
        self._expected[user] = self._expected.get(user, set()) | p.have
        self._out.append(RawSkeleton(user, p.t_ns, p.pos, p.conf, True, f"{self.name}:user{user}"))

    def _lost(self, user: int, now_ns: int) -> None:
        self._emit(user)
        self._expected.pop(user, None)
        self.users.discard(user)
        self._out.append(RawSkeleton.lost(user, now_ns, f"{self.name}:user{user}"))

    def flush(self, now_ns: int) -> None:
        """Emit every pending frame (a sync message)."""
        for user in sorted(self._pending):
            self._emit(user)

    def expire(self, now_ns: int) -> None:
        """Emit pending frames older than one nominal period."""
        period = int(1e9 / self.nominal_hz)
        for user in sorted(self._pending):
            if now_ns - self._pending[user].t_ns >= period:
                self._emit(user)
