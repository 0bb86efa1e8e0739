"""Live skeletons from OpenNI2 + NiTE2 through the ``openni`` package (PyPI ``openni``).

Opening is explicit about what is missing. ``openni2.initialize()`` only looks for a file named
``libOpenNI2.so`` in ``$OPENNI2_REDIST`` (or ``$OPENNI2_REDIST64``), ``.``, ``/lib``, ``/usr/lib``,
``/usr/local/lib`` and ``/lib64``; Debian's ``libopenni2-0`` installs
``/usr/lib/x86_64-linux-gnu/libOpenNI2.so.0`` (the unversioned link comes only with the -dev
package), which it never finds. :func:`locate_openni2` therefore also searches the multiarch
folders for ``libOpenNI2.so`` and ``libOpenNI2.so.0`` and loads the file it finds explicitly.
NiTE2 (proprietary, discontinued, in no registry) is looked for in ``$NITE2_REDIST`` (or
``$NITE2_REDIST64``) and ``.``, as ``nite2.initialize()`` does. Whatever is missing -- the
``openni`` package, the OpenNI2 library, a device, NiTE2 -- :meth:`OpenNI2Source.open` raises
:class:`~hw.sources.base.SourceUnavailable` naming all of it, every place it looked and the
variable to set; nothing is ever published in that case.

Frames: NiTE's ``read_frame()`` blocks until the next depth frame, so a reader thread pulls
frames and converts them (:func:`convert_frame`, pure, tested against fake NiTE objects), and
:meth:`OpenNI2Source.poll` drains what it made. Conversion: NiTE positions are millimetres in
OpenNI's camera space (x to the sensor's right): divided by 1000 and mapped with
:func:`puppetry.human.from_openni`. ``positionConfidence`` is carried as the joint confidence
(NiTE reports 0, 0.5 or 1); a joint at confidence 0 becomes NaN. Only users whose skeleton state
is TRACKED (2) produce positions: a visible but calibrating user produces nothing, a lost user a
``tracked=False`` record. The frame's ``timestamp`` (microseconds, device clock) is mapped onto
the host clock by :class:`~hw.sources.base.DeviceClock`; without one, the arrival time is used.
NiTE's ``UserData.is_tracking()`` is broken in the package (always None) and is never used.
"""

from __future__ import annotations

import glob
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from hw.sources.base import DeviceClock, RawSkeleton, SourceUnavailable
from puppetry.human import NUM_JOINTS

log = logging.getLogger("hw.sources.openni2")

#: NiTE's skeleton state for a tracked skeleton (``nite2.SkeletonState.NITE_SKELETON_TRACKED``).
SKELETON_TRACKED = 2
#: Debian/Ubuntu multiarch library folders, which ``openni2.initialize()`` does not search.
MULTIARCH_DIRS: tuple[str, ...] = tuple(
    sorted(set(glob.glob("/usr/lib/*-linux-gnu")) | {"/usr/lib/x86_64-linux-gnu"})
)
OPENNI2_NAMES: tuple[str, ...] = ("libOpenNI2.so", "libOpenNI2.so.0")
NITE2_NAME = "libNiTE2.so"

HINT_OPENNI2 = (
    "install OpenNI2 (Debian/Ubuntu: `apt-get install libopenni2-0`), or set OPENNI2_REDIST to the "
    "folder holding libOpenNI2.so"
)
HINT_NITE2 = (
    "NiTE2 is proprietary and in no package registry: unpack a NiTE 2.2 redistributable and set "
    "NITE2_REDIST to its Redist folder (the one holding libNiTE2.so and the NiTE2/ data folder)"
)
HINT_DEVICE = (
    "plug in an OpenNI2 depth sensor (Xtion/Carmine via the PS1080 driver; Debian's OpenNI2 has no "
    "Kinect driver), check `lsusb` and the udev rules (60-libopenni2-0.rules), or set "
    "device = \"<file.oni>\" to track a recording"
)


def openni2_search_dirs(env: dict[str, str] | None = None) -> list[str]:
    """Folders searched for libOpenNI2, in order: what ``openni2.initialize()`` tries, then multiarch."""
    env = dict(os.environ) if env is None else env
    dirs: list[str] = []
    redist = env.get("OPENNI2_REDIST64") or env.get("OPENNI2_REDIST")
    if redist:
        dirs.append(redist)
    dirs += [os.path.abspath("."), "/lib", "/usr/lib", "/usr/local/lib", "/lib64", *MULTIARCH_DIRS]
    return list(dict.fromkeys(dirs))


def nite2_search_dirs(env: dict[str, str] | None = None) -> list[str]:
    """Folders searched for libNiTE2.so (``nite2.initialize()``'s list)."""
    env = dict(os.environ) if env is None else env
    dirs: list[str] = []
    redist = env.get("NITE2_REDIST64") or env.get("NITE2_REDIST")
    if redist:
        dirs.append(redist)
    dirs.append(os.path.abspath("."))
    return list(dict.fromkeys(dirs))


def _find(dirs: Iterable[str], names: Sequence[str]) -> tuple[str | None, list[str]]:
    tried: list[str] = []
    for d in dirs:
        for n in names:
            p = os.path.join(d, n)
            tried.append(p)
            if os.path.isfile(p):
                return p, tried
    return None, tried


def locate_openni2(env: dict[str, str] | None = None) -> tuple[str | None, list[str]]:
    """(path of the OpenNI2 library or None, every path tried)."""
    return _find(openni2_search_dirs(env), OPENNI2_NAMES)


def locate_nite2(env: dict[str, str] | None = None) -> tuple[str | None, list[str]]:
    """(path of libNiTE2.so or None, every path tried)."""
    return _find(nite2_search_dirs(env), (NITE2_NAME,))


def _fmt_tried(tried: list[str]) -> str:
    return "\n".join(f"      {p}" for p in tried)


def initialize_openni2(env: dict[str, str] | None = None) -> tuple[Any, str]:
    """Load and initialise OpenNI2; returns (the ``openni2`` module, the library path).

    Raises :class:`SourceUnavailable` (missing ``["openni"]`` or ``["openni2"]``) with the paths tried.
    """
    try:
        from openni import _openni2 as c_api
        from openni import openni2
    except ImportError as exc:
        raise SourceUnavailable(
            f"openni2 source: the Python package `openni` is not installed ({exc}); "
            "install it with `pip install 'creature-puppetry[kinect]'` (PyPI openni>=2.3)",
            ["openni"],
        ) from None
    if openni2.is_initialized():
        return openni2, str(openni2.loaded_dll_directory or "")
    path, tried = locate_openni2(env)
    if path is None:
        e = dict(os.environ) if env is None else env
        unset = "" if (e.get("OPENNI2_REDIST") or e.get("OPENNI2_REDIST64")) else " (OPENNI2_REDIST is not set)"
        raise SourceUnavailable(
            f"openni2 source cannot start:\n  - the OpenNI2 library is missing{unset}: "
            f"no libOpenNI2.so(.0) in\n{_fmt_tried(tried)}\n    fix: {HINT_OPENNI2}",
            ["openni2"],
        )
    try:
        # Load the exact file found, then let the package initialise from it: its own search
        # would miss the multiarch folder and the versioned name.
        if not openni2.loaded_dll_directory:
            c_api.load_dll(path)
            openni2.loaded_dll_directory = os.path.dirname(path)
        openni2.initialize()
    except Exception as exc:  # noqa: BLE001 - any loader/initialise failure means "unusable"
        raise SourceUnavailable(
            f"openni2 source: {path} was found but could not be initialised: {exc}\n  fix: {HINT_OPENNI2}",
            ["openni2"],
        ) from None
    return openni2, path


# -- frame conversion (pure; tested with fake NiTE objects) -------------------------------------


def _state(x: Any) -> int:
    return int(getattr(x, "value", x))


def user_skeleton(user: Any) -> tuple[np.ndarray, np.ndarray]:
    """(positions (15,3) metres stack convention with NaN, conf (15,)) of a NiTE user."""
    pos = np.full((NUM_JOINTS, 3), np.nan)
    conf = np.zeros(NUM_JOINTS)
    joints = user.skeleton.joints
    for j in range(NUM_JOINTS):
        jt = joints[j]
        c = float(jt.positionConfidence)
        if not np.isfinite(c) or c <= 0.0:
            continue
        p = jt.position
        xyz = np.array([float(p.x), float(p.y), float(p.z)]) / 1000.0  # NiTE: millimetres
        if not np.all(np.isfinite(xyz)):
            continue
        pos[j] = (-xyz[0], xyz[1], xyz[2])  # puppetry.human.from_openni: negate x
        conf[j] = min(1.0, c)
    return pos, conf


@dataclass
class ConvertState:
    """What :func:`convert_frame` remembers between frames."""

    clock: DeviceClock = field(default_factory=DeviceClock)
    tracked: set[int] = field(default_factory=set)  # users whose skeleton we reported tracked
    started: set[int] = field(default_factory=set)  # users we asked NiTE to track


def convert_frame(
    frame: Any,
    host_ns: int,
    state: ConvertState,
    start_tracking: Callable[[int], None] | None = None,
    source: str = "openni2",
) -> list[RawSkeleton]:
    """One NiTE ``UserTrackerFrame`` -> records for its users.

    New users get ``start_tracking(id)`` (NiTE tracks a skeleton only when asked). A user with a
    TRACKED skeleton yields a record; a user that is lost, or whose skeleton stopped being
    tracked after having been, yields one ``tracked=False`` record.
    """
    ts = getattr(frame, "timestamp", 0)
    t_ns = state.clock.to_host(int(ts) * 1000, host_ns) if ts else host_ns
    out: list[RawSkeleton] = []
    for user in frame.users:
        uid = int(user.id)
        if user.is_new() and uid not in state.started:
            state.started.add(uid)
            if start_tracking is not None:
                start_tracking(uid)
        if user.is_lost():
            state.started.discard(uid)
            if uid in state.tracked:
                state.tracked.discard(uid)
                out.append(RawSkeleton.lost(uid, t_ns, f"{source}:user{uid}"))
            continue
        if _state(user.skeleton.state) == SKELETON_TRACKED:
            pos, conf = user_skeleton(user)
            state.tracked.add(uid)
            out.append(RawSkeleton(uid, t_ns, pos, conf, True, f"{source}:user{uid}"))
        elif uid in state.tracked:
            state.tracked.discard(uid)
            out.append(RawSkeleton.lost(uid, t_ns, f"{source}:user{uid}"))
    # Users that vanished from the frame without a LOST state are lost too.
    present = {int(u.id) for u in frame.users}
    for uid in sorted(state.tracked - present):
        state.tracked.discard(uid)
        out.append(RawSkeleton.lost(uid, t_ns, f"{source}:user{uid}"))
    return out


# -- the source ----------------------------------------------------------------------------------


class OpenNI2Options(msgspec.Struct, forbid_unknown_fields=True):
    """Settings of :class:`OpenNI2Source` (``[services.<name>.config.openni2]``)."""

    device: str = ""  # an OpenNI URI or an .oni file; empty = any device
    smoothing: float = -1.0  # NiTE skeleton smoothing 0..1; negative keeps NiTE's default
    rate_hz: float = 30.0


class OpenNI2Source:
    """NiTE2 user tracker as a :class:`~hw.sources.base.SkeletonSource`.

    ``tracker`` injects an object with NiTE's ``UserTracker`` interface (``read_frame()``,
    ``start_skeleton_tracking(id)``) instead of opening the libraries; with ``threaded=False``
    each :meth:`poll` reads one frame itself (tests drive fakes that way).
    """

    def __init__(
        self,
        options: OpenNI2Options | None = None,
        *,
        tracker: Any = None,
        threaded: bool = True,
        env: dict[str, str] | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.options = options or OpenNI2Options()
        self.nominal_hz = self.options.rate_hz
        self.name = "openni2"
        self._env = env
        self._clock = clock
        self._tracker = tracker
        self._device: Any = None
        self._threaded = threaded and tracker is None
        self._queue: queue.Queue[RawSkeleton] = queue.Queue(maxsize=1000)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._state = ConvertState()
        self.error: BaseException | None = None
        self.library_path = ""
        self.frames_read = 0

    # -- opening -------------------------------------------------------------------------------

    def open(self) -> None:
        """Initialise OpenNI2, open the device, initialise NiTE2 and a user tracker."""
        if self._tracker is not None:
            return
        problems: list[str] = []
        missing: list[str] = []
        try:
            openni2, self.library_path = initialize_openni2(self._env)
        except SourceUnavailable as exc:
            if "openni2" not in exc.missing:
                raise
            # Say in one go whether NiTE2 is missing too, so the user fixes both at once.
            nite = self._nite_problem()
            if nite is None:
                raise
            raise SourceUnavailable(f"{exc}\n{nite}", [*exc.missing, "nite2"]) from None
        uri = self.options.device or None
        try:
            uris = openni2.Device.enumerate_uris()
        except Exception as exc:  # noqa: BLE001
            uris = []
            log.debug("enumerate_uris failed: %s", exc)
        device = None
        if uri is not None and Path(uri).suffix.lower() == ".oni" and not Path(uri).is_file():
            problems.append(f"  - the recording {uri} does not exist")
            missing.append("device")
        else:
            try:
                device = openni2.Device(uri) if uri else openni2.Device.open_any()
            except Exception as exc:  # noqa: BLE001 - OpenNIError has no useful subclass
                drivers = os.path.join(os.path.dirname(self.library_path), "OpenNI2", "Drivers")
                listed = ", ".join(str(u) for u in uris) or "none"
                problems.append(
                    f"  - no depth sensor: OpenNI2 ({self.library_path}) could not open "
                    f"{uri or 'any device'} ({_oni_message(exc)}); devices listed: {listed}; "
                    f"drivers folder: {drivers}\n    fix: {HINT_DEVICE}"
                )
                missing.append("device")
        nite_path, _ = locate_nite2(self._env)
        nite = self._nite_problem()
        if nite is not None:
            problems.append(nite)
            missing.append("nite2")
        if problems:
            if device is not None:
                device.close()
            raise SourceUnavailable("openni2 source cannot start:\n" + "\n".join(problems), missing)
        self._device = device
        self._tracker = self._open_tracker(nite_path, device)  # type: ignore[arg-type]
        if self.options.smoothing >= 0:
            self._tracker.skeleton_smoothing_factor = float(self.options.smoothing)
        if self._threaded:
            self._thread = threading.Thread(target=self._reader, name="openni2-reader", daemon=True)
            self._thread.start()

    def _nite_problem(self) -> str | None:
        """The message line for a missing NiTE2, or None when libNiTE2.so is found."""
        nite_path, nite_tried = locate_nite2(self._env)
        if nite_path is not None:
            return None
        env = dict(os.environ) if self._env is None else self._env
        unset = "" if (env.get("NITE2_REDIST") or env.get("NITE2_REDIST64")) else " (NITE2_REDIST is not set)"
        return (
            f"  - NiTE2 is missing{unset}: no libNiTE2.so in\n"
            f"{_fmt_tried(nite_tried)}\n    fix: {HINT_NITE2}"
        )

    def _open_tracker(self, nite_path: str, device: Any) -> Any:
        try:
            from openni import nite2
        except ImportError as exc:  # the package imported openni2 already; unlikely
            raise SourceUnavailable(f"openni2 source: cannot import openni.nite2 ({exc})", ["openni"]) from None
        nite_dir = os.path.dirname(nite_path)
        prev = os.getcwd()
        try:
            nite2.initialize(nite_dir)
            # NiTE reads its data folder (NiTE2/) relative to the working directory when a
            # tracker is created, so create it from inside the redistributable folder.
            os.chdir(nite_dir)
            return nite2.UserTracker(device)
        except Exception as exc:  # noqa: BLE001
            raise SourceUnavailable(
                f"openni2 source: NiTE2 at {nite_path} could not start a user tracker: {exc}\n"
                f"  fix: {HINT_NITE2}",
                ["nite2"],
            ) from None
        finally:
            os.chdir(prev)

    # -- reading -------------------------------------------------------------------------------

    def _read_once(self, now_ns: int | None = None) -> list[RawSkeleton]:
        assert self._tracker is not None
        frame = self._tracker.read_frame()
        now = self._clock() if now_ns is None else now_ns
        self.frames_read += 1
        try:
            return convert_frame(frame, now, self._state, self._tracker.start_skeleton_tracking)
        finally:
            close = getattr(frame, "close", None)
            if close is not None:
                close()

    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                recs = self._read_once()
            except Exception as exc:  # noqa: BLE001 - reported through poll()
                self.error = exc
                return
            for r in recs:
                try:
                    self._queue.put_nowait(r)
                except queue.Full:  # the service stalled: drop the oldest, keep the newest
                    try:
                        self._queue.get_nowait()
                    except queue.Empty:
                        pass
                    self._queue.put_nowait(r)

    def poll(self, now_ns: int) -> list[RawSkeleton]:
        """Records converted since the last poll."""
        if not self._threaded and self._tracker is not None:
            return self._read_once(now_ns)  # unthreaded (injected tracker): the caller's clock
        if self.error is not None:
            raise RuntimeError(f"openni2 reader stopped: {self.error}") from self.error
        out: list[RawSkeleton] = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def due_ns(self) -> int | None:
        return None

    @property
    def finished(self) -> bool:
        return False

    def close(self) -> None:
        """Stop the reader and release the tracker and the device."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        for obj in (self._tracker, self._device):
            close = getattr(obj, "close", None)
            if close is not None:
                try:
                    close()
                except Exception:  # noqa: BLE001, S110 - closing anyway; nothing to recover
                    pass
        self._device = None


def _oni_message(exc: BaseException) -> str:
    """OpenNIError's message without the ctypes noise."""
    args: tuple[object, ...] = tuple(getattr(exc, "args", ()))
    if len(args) >= 2 and isinstance(args[1], bytes):
        return args[1].decode(errors="replace")
    return str(exc)
