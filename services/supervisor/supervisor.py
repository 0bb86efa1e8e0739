"""The supervisor: starts services in dependency order, watches heartbeats, restarts, stops.

Behaviour (defaults come from the launch file, see :mod:`services.supervisor.launch`):

- **Specs.** Each service gets a :class:`~services.runtime.config.NodeSpec` written to
  ``<run_dir>/specs/<name>.json`` and runs as ``python -m services.node SPEC`` in its own process
  group (``start_new_session``), stdin from /dev/null, stdout/stderr inherited or appended to
  ``<log_dir>/<name>.log``. ``expect_subscribers`` holds, for each declared output, the number of
  other enabled services whose declared inputs contain it, plus the supervisor itself on
  ``sys.heartbeat``; services that can only start after this one (``after``, transitively) and
  have not started yet are not counted (they cannot subscribe before it has started, so waiting
  for them would only stall for ``wait_subscribers_s``), nor are services that ended for good.
- **Start.** A service is *started* at its first heartbeat (matched by pid, so a predecessor's
  last heartbeat does not count). A waiting service is spawned once every ``after`` dependency
  has started at least once (or finished). A dependency that fails for good without ever
  starting fails its dependents. No first heartbeat within ``start_timeout_s`` is a failed
  start: the group is SIGKILLed and it counts as a failure.
- **Watch.** A running service silent for ``heartbeat_timeout_s`` is SIGKILLed (its group) and
  handled as a failure. Exit code 0 is *finished* (``never``/``on-failure``) or restarted
  (``always``); anything else is a failure. Failures restart (unless ``restart = "never"``) after
  a capped exponential backoff (``backoff_initial_s`` doubling up to ``backoff_max_s``; reset
  after ``backoff_reset_s`` of stable running). More than ``max_restarts`` restarts within
  ``restart_window_s`` mark the service *failed*.
- **Stalls.** A running service that declares inputs and outputs, keeps heartbeating, and
  publishes nothing for ``stall_timeout_s`` (default 5 s, 0: never) while valid frames keep
  arriving (``frames_in - rejected`` grows: garbage does not count), and every input that a
  service of the launch produces has a running producer with a non-zero rate (a blend without
  its mapping is waiting, not stalled), is *stalled*: shown as
  ``stalled`` (table, ``supervisor.json``), logged, and handled as a failure: SIGKILLed and
  restarted, unless ``restart = "never"`` (then only shown). Issue 17 item 1: one frame with an
  absurd time once left the blend "running, 0.0 Hz" for good.
- **Warm standby.** While every service is up, one extra process waits with its imports done
  (``services.runtime.standby``); the next restart of any service adopts it, so a restart
  costs the service's own start, not a new interpreter (1 s budget: measured 0.08-0.33 s warm
  against 0.26-0.84 s cold). ``[launch] warm_standby = false`` turns it off.
- **Stop.** On SIGINT/SIGTERM, when an ``on_exit = "shutdown"`` service ends for good, when a
  ``critical`` service fails for good, or when every service has ended: services are stopped one
  at a time in reverse start order: SIGINT to the process group, up to ``stop_timeout_s``, then
  SIGKILL to the group. A second SIGINT/SIGTERM hurries the stop: each service left gets
  SIGUSR1 (its ``close()`` runs without grace periods: the servo skips its ease to rest but
  still switches torque to its safe state, the recorder closes its file) and up to
  ``HURRY_TIMEOUT_S`` before SIGKILL; a third one SIGKILLs at once. The log says which. The
  exit code is 0 unless a service failed (1).
- **No orphans.** Children set PR_SET_PDEATHSIG (SIGTERM) against the supervisor's pid, so even a
  SIGKILLed supervisor takes its services with it. PDEATHSIG fires when the *thread* that
  spawned the child exits, so children are spawned only from the thread running :meth:`run`.
- **Run dir.** ``<run_dir>/supervisor.json`` (pid, launch file, per-service state, pid,
  restarts, timestamps) is rewritten atomically on every change and left behind with
  ``"state": "stopped"`` at the end, so tools can find a running stack (check ``state`` and that
  ``pid`` is alive) and inspect the last one. ``<run_dir>/supervisor.lock`` (flock) keeps two
  supervisors off one run dir. Stale peer files of the launch's services are removed at start.
"""

from __future__ import annotations

import fcntl
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Collection
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

import msgspec
import zmq

import services
from protocol import frames as f
from protocol.codec import FrameDecoder
from services.runtime.bus import Bus, CurveKeys
from services.runtime.config import NodeSpec
from services.runtime.node import PERMANENT_EXIT_CODES
from services.runtime.paths import UnsafeRunDir, ensure_private_dir, prepare_run_dir, write_private
from services.runtime.paths import run_dir as default_run_dir
from services.supervisor.launch import LaunchFile, ServiceDef
from services.supervisor.standby import MAX_DEAD_STANDBYS, Standby, preload_modules

#: Thread-pool sizes every service gets as 1 unless the environment sets them (_child_env).
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
log = logging.getLogger("services.supervisor")

State = Literal[
    "waiting", "starting", "running", "backoff", "stopping", "finished", "failed", "stopped"
]
#: States a service never leaves (until the stack is launched again).
TERMINAL: frozenset[str] = frozenset({"finished", "failed", "stopped"})

#: The supervisor's bus name; service names cannot start with "_", so it never collides.
BUS_NAME = "_supervisor"
#: How often the supervisor rescans the peer directory (new services' endpoints).
PEER_REFRESH_NS = 50_000_000
#: After a second Ctrl-C: how long a service may take to close without grace periods (servo
#: torque off: a few bus transactions; recorder: its last chunk and summary) before SIGKILL.
HURRY_TIMEOUT_S = 2.0


class SupervisorError(RuntimeError):
    """The supervisor cannot run (e.g. the stack is already running)."""


# -- pure bookkeeping ------------------------------------------------------------------------


class RestartTracker:
    """Restart-window and backoff bookkeeping for one service; times are passed in (seconds).

    ``on_failure(now)`` returns the delay before the next restart, or ``None`` when the service
    has used up ``max_restarts`` within ``window_s`` and must be marked failed.
    """

    def __init__(
        self, max_restarts: int, window_s: float, backoff_initial_s: float, backoff_max_s: float
    ) -> None:
        self.max_restarts = max_restarts
        self.window_s = window_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.restart_times: deque[float] = deque()
        self.consecutive = 0  # failures since the last stable run: the backoff exponent
        self.total = 0  # restarts ever

    def in_window(self, now: float) -> int:
        """Restarts within the window ending at ``now``."""
        while self.restart_times and self.restart_times[0] <= now - self.window_s:
            self.restart_times.popleft()
        return len(self.restart_times)

    def on_failure(self, now: float) -> float | None:
        """Record a failure at ``now``: the restart delay, or None to give up."""
        if self.in_window(now) >= self.max_restarts:
            return None
        delay = min(self.backoff_max_s, self.backoff_initial_s * (2.0**self.consecutive))
        self.consecutive += 1
        self.total += 1
        self.restart_times.append(now)
        return delay

    def mark_stable(self) -> None:
        """The service has run without trouble long enough: the next failure backs off afresh."""
        self.consecutive = 0


def transitive_dependents(launch: LaunchFile) -> dict[str, frozenset[str]]:
    """For each enabled service, the enabled services that start only after it (transitively)."""
    direct: dict[str, set[str]] = {n: set() for n in launch.order}
    for n in launch.order:
        for d in launch.services[n].after:
            direct[d].add(n)
    out: dict[str, frozenset[str]] = {}
    for n in launch.order:
        seen: set[str] = set()
        todo = list(direct[n])
        while todo:
            m = todo.pop()
            if m not in seen:
                seen.add(m)
                todo.extend(direct[m])
        out[n] = frozenset(seen)
    return out


def _subscribers(
    launch: LaunchFile, name: str, not_subscribing: Collection[str]
) -> list[ServiceDef]:
    """Other enabled services, except ``not_subscribing`` (services that will not subscribe
    soon): the candidates for subscribing to ``name``'s outputs."""
    return [o for o in launch.enabled() if o.name != name and o.name not in not_subscribing]


def topic_subscribers(
    launch: LaunchFile, name: str, not_subscribing: Collection[str] = ()
) -> dict[str, list[str]]:
    """For each of service ``name``'s declared outputs, then ``sys.heartbeat`` (every service
    publishes it): the other enabled services whose declared inputs contain it, skipping
    ``not_subscribing``, in start order. The supervisor itself is not listed. What
    :func:`expected_subscribers` counts and ``puppet launch --graph`` draws
    (:mod:`services.supervisor.graph`)."""
    svc = launch.services[name]
    others = _subscribers(launch, name, not_subscribing)
    return {
        topic: [other.name for other in others if topic in other.declaration.inputs]
        for topic in dict.fromkeys([*svc.declaration.outputs, "sys.heartbeat"])
    }


def expected_subscribers(
    launch: LaunchFile, name: str, not_subscribing: Collection[str] = ()
) -> dict[str, int]:
    """The ``expect_subscribers`` of service ``name``: topic -> subscribers to wait for.

    Counts other enabled services whose declared inputs contain each of ``name``'s declared
    outputs (:func:`topic_subscribers`), skipping ``not_subscribing`` (services that will not
    subscribe soon); the supervisor adds itself on ``sys.heartbeat``.
    """
    counts: dict[str, int] = {}
    for topic, subs in topic_subscribers(launch, name, not_subscribing).items():
        n = len(subs)
        if topic == "sys.heartbeat":
            n += 1  # the supervisor: a service counts as started at its first heartbeat
        if n:
            counts[topic] = n
    return counts


def expected_subscriber_names(
    launch: LaunchFile, name: str, not_subscribing: Collection[str] = ()
) -> list[str]:
    """The other enabled services that subscribe to any of ``name``'s declared outputs (skipping
    ``not_subscribing``): ``name`` waits for each of them by name, not only by count, so a
    watching tool cannot stand in for a service that has not connected yet."""
    outputs = set(launch.services[name].declaration.outputs)
    return sorted(
        other.name
        for other in _subscribers(launch, name, not_subscribing)
        if outputs & set(other.declaration.inputs)
    )


def build_spec(
    launch: LaunchFile,
    name: str,
    run_dir: Path,
    supervisor_pid: int,
    not_subscribing: Collection[str] = (),
    restart: bool = False,
) -> NodeSpec:
    """The NodeSpec the supervisor hands to service ``name``.

    A first start waits for its subscribers by name (the start of a stream, a recording's first
    frames, must not be lost); a ``restart`` waits by count only: its subscribers are running
    and reconnect by themselves within 20 ms, and the service must be back fast (measured: by
    name, a restarted servo's first heartbeat came 1.07 s after the kill, over the 1 s budget).
    """
    svc = launch.services[name]
    transport, host, port = launch.bind_of(name)
    return NodeSpec(
        name=name,
        type=svc.type,
        run_dir=str(run_dir),
        config=dict(svc.config),
        transport=transport,
        host=host,
        port=port,
        static_peers=launch.peers_of(name),
        expect_subscribers=expected_subscribers(launch, name, not_subscribing),
        expect_subscriber_names=[] if restart else expected_subscriber_names(
            launch, name, not_subscribing
        ),
        wait_subscribers_s=launch.wait_subscribers_s,
        heartbeat_s=launch.heartbeat_s,
        log_level=launch.log_level,
        launch_text=launch.text,
        supervisor_pid=supervisor_pid,
        curve=launch.curve,
        nice=svc.nice,
    )


# -- process helpers -------------------------------------------------------------------------


def _killpg(pgid: int, sig: int) -> None:
    """Signal a process group; a group that is already gone is fine."""
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _has_exited(pid: int) -> bool:
    """True if our child ``pid`` has exited, *without* reaping it.

    Leaving the zombie in place keeps its pid (and so its process-group id) reserved, so the
    caller can still SIGKILL leftovers in the group without hitting a recycled pid.
    """
    try:
        return os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
    except ChildProcessError:
        return True


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


def _write_atomic(path: Path, data: bytes) -> None:
    # 0600: specs hold the launch text and key paths; supervisor.json the stack's pids.
    write_private(path, data)


# -- the supervisor --------------------------------------------------------------------------


@dataclass
class ServiceState:
    """What the supervisor knows about one service (read by the status table)."""

    svc: ServiceDef
    tracker: RestartTracker
    state: State = "waiting"
    proc: subprocess.Popen[bytes] | None = None
    pid: int = 0
    ever_started: bool = False
    spawned_ns: int = 0  # supervisor clock (CLOCK_MONOTONIC, comparable across processes)
    started_ns: int = 0  # first heartbeat of the current process
    running_since_ns: int = 0
    last_hb_ns: int = 0
    last_hb: f.Heartbeat | None = None
    backoff_until_ns: int = 0
    kill_reason: str = ""  # set when the supervisor killed it (the exit is then a failure)
    exit_code: int | None = None
    reason: str = ""  # why it is finished/failed/in backoff
    last_log: str = ""
    spawn_count: int = 0
    #: Stall watch: supervisor time and valid input count when the output last advanced.
    progress_ns: int = 0
    progress_in: int = 0
    progress_out: int = -1
    stalled: bool = False

    @property
    def name(self) -> str:
        return self.svc.name

    @property
    def shown_state(self) -> str:
        """The state as shown (table, ``supervisor.json``): ``stalled`` for a running service
        that produces nothing while its inputs flow."""
        return "stalled" if self.stalled and self.state == "running" else self.state

    @property
    def restarts(self) -> int:
        return self.tracker.total


LogCallback = Callable[[str, str, str], None]  # service, level, message
TickCallback = Callable[["Supervisor"], None]


class Supervisor:
    """Runs one launch file until it stops; see the module docstring for the behaviour.

    Parameters
    ----------
    launch: the validated launch file.
    log_dir: append each service's stdout/stderr to ``<log_dir>/<name>.log`` instead of
        inheriting the supervisor's.
    run_dir: override ``services.runtime.paths.run_dir(launch.name)``.
    on_log: called with every ``sys.log`` frame (service, level, message). Default: re-log
        through this module's logger when children's output goes to files (otherwise their
        stderr already shows it).
    poll_ms: bus poll timeout of the loop (its reaction granularity).
    """

    def __init__(
        self,
        launch: LaunchFile,
        *,
        log_dir: Path | None = None,
        run_dir: Path | None = None,
        on_log: LogCallback | None = None,
        poll_ms: int = 25,
    ) -> None:
        self.launch = launch
        self.log_dir = log_dir
        self.run_dir = run_dir or default_run_dir(launch.name)
        self.poll_ms = poll_ms
        self.on_log = on_log
        self.pid = os.getpid()
        self.states: dict[str, ServiceState] = {
            n: ServiceState(
                svc=s,
                tracker=RestartTracker(
                    s.max_restarts, s.restart_window_s, s.backoff_initial_s, s.backoff_max_s
                ),
            )
            for n, s in launch.services.items()
            if s.enabled
        }
        self.dependents = transitive_dependents(launch)
        self.spawn_order: list[str] = []  # first spawn of each service: the reverse stop order
        self.stop_reason = ""
        self.phase = "starting"
        self.exit_code: int | None = None
        self._hurry = False  # a second signal: close without grace periods (SIGUSR1)
        self._force = False  # a third one: SIGKILL
        self._hurry_signal = "SIGINT"
        self._announced = 0
        self._signals = 0  # SIGINT/SIGTERM received
        self._hurry_timeout_s = min(HURRY_TIMEOUT_S, self.launch.stop_timeout_s)
        self._dirty = True
        self._bus: Bus | None = None
        self._poller = zmq.Poller()
        self._lock: IO[bytes] | None = None
        self._decoder = FrameDecoder(logging.getLogger("services.supervisor.decode"))
        self._next_peer_refresh = 0
        self._standby: Standby | None = None
        self._dead_standbys = 0

    # -- public ---------------------------------------------------------------------------------

    @property
    def services(self) -> list[ServiceState]:
        """Every enabled service's state, in start order."""
        return [self.states[n] for n in self.launch.order]

    @property
    def standby_state(self) -> str:
        """The warm standby, for displays: ``ready (pid N)``, ``importing (pid N)``, ``none``
        (none at the moment: the stack is starting, or one was just used) or ``off``."""
        if not self.launch.warm_standby:
            return "off"
        sb = self._standby
        if sb is None:
            return "none"
        return f"{'ready' if sb.is_ready else 'importing'} (pid {sb.pid})"

    def request_stop(self, reason: str = "stop requested") -> None:
        """Stop the stack (safe from a signal handler); the first reason given is kept."""
        if not self.stop_reason:
            self.stop_reason = reason

    def run(self, on_tick: TickCallback | None = None) -> int:
        """Start the stack, supervise it until it stops, stop it; returns the exit code.

        Installs SIGINT/SIGTERM handlers when called from the main thread (restored after).
        ``on_tick`` is called about every ``poll_ms`` (the CLI draws its table from it).
        """
        self._prepare()
        old_handlers: dict[signal.Signals, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                old_handlers[signum] = signal.signal(signum, self._on_signal)
        try:
            self.phase = "running"
            log.info(
                "launch %s: %d services, run dir %s",
                self.launch.name,
                len(self.states),
                self.run_dir,
            )
            while not self.stop_reason:
                self._step(self._poll(self.poll_ms))
                if on_tick is not None:
                    on_tick(self)
                self._flush_status()
        except BaseException:
            self.stop_reason = self.stop_reason or "supervisor error"
            raise
        finally:
            try:
                self._stop_all(on_tick)
            finally:
                failed = [s.name for s in self.services if s.state == "failed"]
                self.exit_code = 1 if failed else 0
                self.phase = "stopped"
                self._dirty = True
                self._flush_status()
                if self._bus is not None:
                    self._bus.close()
                if self._lock is not None:
                    self._lock.close()
                for signum, handler in old_handlers.items():
                    signal.signal(signum, handler)
        if failed:
            log.error("stopped (%s); failed: %s", self.stop_reason + self._escalated(), ", ".join(failed))
        else:
            log.info("stopped (%s)", self.stop_reason + self._escalated())
        return self.exit_code

    def _escalated(self) -> str:
        if self._force:
            return f"; killed by a {self._nth()} {self._hurry_signal}"
        return f"; hurried by a {self._nth()} {self._hurry_signal}" if self._hurry else ""

    # -- setup ----------------------------------------------------------------------------------

    def _prepare(self) -> None:
        try:
            # Refuse a run dir (or run base) another local user could write to (issue 17 item 2).
            prepare_run_dir(self.run_dir)
            ensure_private_dir(self.run_dir / "specs")
        except UnsafeRunDir as exc:
            raise SupervisorError(str(exc)) from None
        fd = os.open(self.run_dir / "supervisor.lock", os.O_WRONLY | os.O_CREAT, 0o600)
        lock = os.fdopen(fd, "wb")  # held for the run
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()
            raise SupervisorError(
                f"stack {self.launch.name!r} is already running (run dir {self.run_dir})"
            ) from None
        self._lock = lock
        # Peer files left by a killed predecessor would make subscribers dial dead endpoints.
        for name in self.launch.services:
            try:
                (self.run_dir / "peers" / f"{name}.json").unlink()
            except FileNotFoundError:
                pass
        if self.log_dir is not None:
            self.log_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        self._bus = Bus(
            BUS_NAME,
            self.run_dir,
            ("sys.heartbeat", "sys.log"),
            publish=False,
            transport=self.launch.transport,
            host=self.launch.host,
            static_peers=self.launch.static_peers,
            curve=CurveKeys.load(self.launch.curve) if self.launch.curve is not None else None,
        )
        self._poller.register(self._bus.sub, zmq.POLLIN)
        self._flush_status()

    def _on_signal(self, signum: int, _frame: object) -> None:
        # A signal while stopping (the operator pressing Ctrl-C again) hurries the stop: no more
        # grace periods, but every service still closes (servo torque to its safe state, the
        # recorder's file). A third one kills. Only signals escalate; several internal stop
        # reasons in one step must not. Logged from the loop (_escalation), not from here.
        self._signals += 1
        if self.stop_reason:
            if self._hurry:
                self._force = True
            self._hurry = True
            self._hurry_signal = signal.Signals(signum).name
        self.request_stop(f"{signal.Signals(signum).name} received")

    def _escalation(self) -> None:
        """Log a hurried or forced stop once, saying what it does."""
        if self._force and self._announced < 2:
            self._announced = 2
            log.warning("%s %s: killing every service left (SIGKILL); the servos' bus watchdog stops "
                        "them, torque may stay on", self._nth(), self._hurry_signal)
        elif self._hurry and self._announced < 1:
            self._announced = 1
            log.warning("%s %s: hurried stop: skipping the ease to rest; every service left gets "
                        "SIGUSR1 and %g s to close (servo torque to its safe state, recorder file closed); "
                        "one more kills them", self._nth(), self._hurry_signal, self._hurry_timeout_s)

    def _nth(self) -> str:
        return {1: "first", 2: "second", 3: "third"}.get(self._signals, f"{self._signals}th")

    # -- the loop -------------------------------------------------------------------------------

    def _poll(self, timeout_ms: int) -> int:
        """Wait up to ``timeout_ms`` for bus traffic, handle it; returns the clock."""
        assert self._bus is not None
        self._poller.poll(timeout_ms)
        now = time.monotonic_ns()
        self._drain_bus(now)
        if now >= self._next_peer_refresh:
            self._bus.refresh_peers()
            self._next_peer_refresh = now + PEER_REFRESH_NS
        return now

    def _step(self, now: int) -> None:
        self._reap(now)
        self._check_timeouts(now)
        self._start_ready(now)
        self._keep_standby()
        if not self.stop_reason and all(s.state in TERMINAL for s in self.states.values()):
            self.stop_reason = "every service has ended"

    def _drain_bus(self, now: int) -> None:
        assert self._bus is not None
        for topic, payload in self._bus.recv_all():
            frame = self._decoder.decode(topic, payload) if topic else None
            if isinstance(frame, f.Heartbeat):
                self._on_heartbeat(frame, now)
            elif isinstance(frame, f.Log):
                self._on_log(frame)

    def _on_heartbeat(self, hb: f.Heartbeat, now: int) -> None:
        st = self.states.get(hb.service)
        if st is None or hb.pid != st.pid or st.proc is None:
            return  # another stack's service, or the last words of a previous process
        st.last_hb = hb
        st.last_hb_ns = now
        self._watch_stall(st, hb, now)
        if st.state == "starting":
            st.state = "running"
            st.started_ns = now
            st.running_since_ns = now
            st.ever_started = True
            self._dirty = True
            log.info("%s: started (pid %d)", st.name, st.pid)

    def _watch_stall(self, st: ServiceState, hb: f.Heartbeat, now: int) -> None:
        """The stall rule (module docstring): outputs stopped while valid inputs arrive."""
        decl = st.svc.declaration
        limit = st.svc.stall_timeout_s
        if limit <= 0 or not decl.inputs or not decl.outputs:
            return
        valid_in = hb.frames_in - hb.rejected
        if hb.frames_out != st.progress_out or st.progress_ns == 0 or valid_in < st.progress_in:
            if st.stalled:
                log.warning("%s: output resumed (no longer stalled)", st.name)
                st.stalled = False
                self._dirty = True
            st.progress_ns, st.progress_in, st.progress_out = now, valid_in, hb.frames_out
            return
        if not self._inputs_flow(st):
            # Waiting on an input whose producers are down or silent (a blend without its
            # mapping): not stalled, and a restart would not help. The window starts again.
            st.progress_ns, st.progress_in, st.progress_out = now, valid_in, hb.frames_out
            return
        inputs = valid_in - st.progress_in
        quiet_s = (now - st.progress_ns) / 1e9
        if quiet_s < limit or inputs < max(3, int(limit)):  # inputs flow: about 1 Hz or more
            return
        if not st.stalled:
            st.stalled = True
            self._dirty = True
            why = (f"stalled: no output for {quiet_s:.1f} s while {inputs} valid frames arrived "
                   f"({hb.refused} refused so far)")
            st.reason = why
            if st.svc.restart == "never":
                log.error("%s: %s (restart = never: left running)", st.name, why)
            elif not st.kill_reason and st.proc is not None:
                st.kill_reason = why
                log.warning("%s: %s; killing pid %d", st.name, why, st.pid)
                _killpg(st.pid, signal.SIGKILL)

    def _inputs_flow(self, st: ServiceState) -> bool:
        """Every input topic that services of this launch produce has a producer running, not
        stalled, with a non-zero output rate (topics from outside the launch are not known)."""
        for topic in st.svc.declaration.inputs:
            producers = [o for o in self.states.values()
                         if o is not st and topic in o.svc.declaration.outputs and o.svc.enabled]
            if producers and not any(
                o.state == "running" and not o.stalled and o.last_hb is not None and o.last_hb.rate_hz > 0
                for o in producers
            ):
                return False
        return True

    def _on_log(self, frame: f.Log) -> None:
        st = self.states.get(frame.service)
        if st is not None:
            st.last_log = frame.message
        if self.on_log is not None:
            self.on_log(frame.service, frame.level, frame.message)
        elif self.log_dir is not None:
            level = getattr(logging, frame.level.upper(), logging.WARNING)
            log.log(level, "[%s] %s", frame.service, frame.message)

    def _reap(self, now: int) -> None:
        for st in self.states.values():
            if st.proc is None or not _has_exited(st.pid):
                continue
            _killpg(st.pid, signal.SIGKILL)  # anything the service left behind in its group
            code = st.proc.wait()
            st.proc = None
            st.exit_code = code
            self._dirty = True
            self._on_exit(st, code, now)

    def _on_exit(self, st: ServiceState, code: int, now: int) -> None:
        svc = st.svc
        if st.kill_reason:
            self._failure(st, st.kill_reason, now)
        elif code == 0 and svc.restart != "always":
            self._end(st, "finished", "exited with code 0")
        elif code == 0:
            self._failure(st, "exited with code 0 (restart = always)", now, crashed=False)
        elif code in PERMANENT_EXIT_CODES:
            # A bad config or a missing device does not fix itself: restarting only spams.
            self._end(st, "failed", f"{_describe_exit(code)}: {PERMANENT_EXIT_CODES[code]}; not restarted")
        else:
            self._failure(st, _describe_exit(code), now)

    def _failure(self, st: ServiceState, why: str, now: int, *, crashed: bool = True) -> None:
        svc = st.svc
        if svc.restart == "never":
            self._end(st, "failed", why)
            return
        delay = st.tracker.on_failure(now / 1e9)
        if delay is None:
            self._end(
                st,
                "failed",
                f"{why}; gave up after {svc.max_restarts} restarts within "
                f"{svc.restart_window_s:g} s",
            )
            return
        st.state = "backoff"
        st.reason = why
        st.backoff_until_ns = now + int(delay * 1e9)
        (log.warning if crashed else log.info)(
            "%s: %s; restarting in %.2f s (restart %d, %d within %g s)",
            st.name,
            why,
            delay,
            st.tracker.total,
            st.tracker.in_window(now / 1e9),
            svc.restart_window_s,
        )

    def _end(self, st: ServiceState, state: State, why: str) -> None:
        """The service ends for good: finished or failed; apply on_exit and critical."""
        st.state = state
        st.reason = why
        self._dirty = True
        if state == "failed":
            log.error("%s: failed: %s", st.name, why)
        else:
            log.info("%s: finished (%s)", st.name, why)
        if state == "failed" and st.svc.critical:
            self.request_stop(f"critical service {st.name} failed")
        elif st.svc.on_exit == "shutdown":
            self.request_stop(f"{st.name} {state} (on_exit = shutdown)")

    def _check_timeouts(self, now: int) -> None:
        for st in self.states.values():
            if st.proc is None or st.kill_reason:
                continue
            if st.state == "starting" and now - st.spawned_ns > self.launch.start_timeout_s * 1e9:
                st.kill_reason = f"no first heartbeat within {self.launch.start_timeout_s:g} s"
            elif (
                st.state == "running"
                and now - st.last_hb_ns > self.launch.heartbeat_timeout_s * 1e9
            ):
                st.kill_reason = f"no heartbeat for {self.launch.heartbeat_timeout_s:g} s"
            elif st.state == "running":
                if now - st.running_since_ns >= st.svc.backoff_reset_s * 1e9:
                    st.tracker.mark_stable()
                continue
            else:
                continue
            log.warning("%s: %s; killing pid %d", st.name, st.kill_reason, st.pid)
            _killpg(st.pid, signal.SIGKILL)

    def _start_ready(self, now: int) -> None:
        for name in self.launch.order:
            st = self.states[name]
            if st.state == "waiting":
                deps = [self.states[d] for d in st.svc.after]
                dead = [d.name for d in deps if d.state == "failed" and not d.ever_started]
                if dead:
                    self._end(st, "failed", f"dependency {', '.join(dead)} failed to start")
                elif all(d.ever_started or d.state == "finished" for d in deps):
                    self._spawn(st, now)
            elif st.state == "backoff" and now >= st.backoff_until_ns:
                self._spawn(st, now)
            if self.stop_reason:
                return

    def _not_subscribing(self, name: str) -> set[str]:
        """Services that will not subscribe to ``name``'s outputs any time soon."""
        after_me = self.dependents[name]
        return {
            n
            for n, s in self.states.items()
            if s.state in TERMINAL or (n in after_me and s.state == "waiting")
        }

    def _spawn(self, st: ServiceState, now: int) -> None:
        spec = build_spec(
            self.launch, st.name, self.run_dir, self.pid, self._not_subscribing(st.name),
            restart=st.spawn_count > 0,
        )
        spec_path = self.run_dir / "specs" / f"{st.name}.json"
        _write_atomic(spec_path, msgspec.json.encode(spec))
        log_path = self.log_dir / f"{st.name}.log" if self.log_dir is not None else None
        out: IO[bytes] | None = None
        if log_path is not None:
            out = open(log_path, "ab")  # noqa: SIM115 - closed below
            out.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} starting {st.name}\n".encode())
            out.flush()
        # A ready standby becomes this service; one still importing stays for the next restart.
        proc = self._standby.assign(spec_path, log_path) if self._standby is not None else None
        warm = proc is not None
        if warm:
            self._standby = None
        try:
            if proc is None:
                proc = subprocess.Popen(
                    [sys.executable, "-m", "services.node", str(spec_path)],
                    stdin=subprocess.DEVNULL,
                    stdout=out,
                    stderr=out,
                    env=self._child_env(),
                    start_new_session=True,
                )
        except OSError as exc:
            self._failure(st, f"cannot start: {exc}", now)
            return
        finally:
            if out is not None:
                out.close()
        st.proc = proc
        st.pid = proc.pid
        st.state = "starting"
        st.spawned_ns = time.monotonic_ns()
        st.started_ns = 0
        st.kill_reason = ""
        st.stalled = False
        st.progress_ns, st.progress_in, st.progress_out = 0, 0, -1
        st.exit_code = None
        st.last_hb = None
        st.spawn_count += 1
        self._dirty = True
        if st.name not in self.spawn_order:
            self.spawn_order.append(st.name)
        log.info("%s: spawned pid %d%s", st.name, proc.pid, " (warm standby)" if warm else "")

    def _child_env(self) -> dict[str, str]:
        env = os.environ.copy()
        # Children must import this code base (and node types living next to it, such as the
        # test nodes) whatever the working directory, installed or not.
        root = str(Path(services.__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        # One BLAS thread per service unless the user says otherwise: every service is one loop,
        # and a thread pool per process oversubscribes the machine. With OpenBLAS's spinning
        # waits that starved the start on 2 cores: in 2 of 3 `make demo` starts, 5 services
        # loading the profile at once missed the 10 s first-heartbeat timeout, each still inside
        # a 290 x 1176 SVD that takes 0.03 s alone.
        for var in BLAS_THREAD_VARS:
            env.setdefault(var, "1")
        return env

    def _keep_standby(self) -> None:
        """Have one warm standby while the stack is up (see services.supervisor.standby)."""
        if not self.launch.warm_standby or self.stop_reason or self._dead_standbys >= MAX_DEAD_STANDBYS:
            return
        if self._standby is not None:
            if self._standby.alive():
                was_ready = self._standby.is_ready
                if self._standby.ready() and not was_ready:
                    self._dirty = True  # supervisor.json shows it
                return
            code = self._standby.proc.returncode
            self._standby = None
            self._dead_standbys += 1
            self._dirty = True
            log.warning(
                "warm standby exited unused (code %s)%s", code,
                "; restarts start cold from now on" if self._dead_standbys >= MAX_DEAD_STANDBYS else "",
            )
            return
        # Not while anything starts: the new process would compete with the one waited for.
        if any(s.state in ("waiting", "starting") for s in self.states.values()):
            return
        types = [s.svc.type for s in self.states.values()]
        try:
            self._standby = Standby.start(preload_modules(types), self._child_env(), to_devnull=self.log_dir is not None)
        except OSError as exc:
            self._dead_standbys += 1
            log.warning("cannot start a warm standby: %s", exc)
            return
        self._dirty = True

    # -- stopping -------------------------------------------------------------------------------

    def _stop_all(self, on_tick: TickCallback | None) -> None:
        self.phase = "stopping"
        log.info("stopping: %s", self.stop_reason)
        if self._standby is not None:
            self._standby.close()
            self._standby = None
        for st in self.states.values():
            if st.proc is None and st.state not in TERMINAL:
                st.state = "stopped"
                st.reason = "stack stopped"
        self._dirty = True
        self._flush_status()
        for name in reversed(self.spawn_order):
            st = self.states[name]
            if st.proc is not None:
                self._stop_one(st, on_tick)

    def _stop_one(self, st: ServiceState, on_tick: TickCallback | None) -> None:
        assert st.proc is not None
        st.state = "stopping"
        self._dirty = True
        self._flush_status()

        def wait(seconds: float, until: Callable[[], bool]) -> None:
            deadline = time.monotonic() + seconds
            while not _has_exited(st.pid) and time.monotonic() < deadline and not until():
                if self._bus is not None:
                    self._poll(10)
                else:
                    time.sleep(0.01)
                self._escalation()
                if on_tick is not None:
                    on_tick(self)

        self._escalation()
        sent = ""
        if not self._hurry:
            sent = "SIGINT"
            _killpg(st.pid, signal.SIGINT)
            wait(self.launch.stop_timeout_s, lambda: self._hurry)
        waited = self.launch.stop_timeout_s
        if self._hurry and not self._force and not _has_exited(st.pid):
            sent = "SIGUSR1"
            _killpg(st.pid, signal.SIGUSR1)  # the runner: close() now, without grace periods
            wait(self._hurry_timeout_s, lambda: self._force)
            waited = self._hurry_timeout_s
        killed = not _has_exited(st.pid)
        if killed and self._force:
            log.warning("%s: killed (%s %s)", st.name, self._nth(), self._hurry_signal)
        elif killed:
            log.warning("%s: still running %g s after %s; sending SIGKILL", st.name, waited, sent)
        _killpg(st.pid, signal.SIGKILL)  # the service, if still there, and anything it left
        try:
            code = st.proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:  # unkillable (stuck in the kernel): report, go on
            log.error("%s: pid %d did not die after SIGKILL", st.name, st.pid)
            code = -signal.SIGKILL
        st.proc = None
        st.exit_code = code
        st.state = "stopped"
        if killed:
            st.reason = f"killed ({self._nth()} {self._hurry_signal})" if self._force else "killed after stop timeout"
        else:
            st.reason = _describe_exit(code) + (" (hurried stop)" if sent == "SIGUSR1" else "")
        self._dirty = True
        self._flush_status()

    # -- status file ----------------------------------------------------------------------------

    def status_dict(self) -> dict[str, Any]:
        """The content of ``supervisor.json``."""
        return {
            "pid": self.pid,
            "name": self.launch.name,
            "launch": str(self.launch.path),
            "run_dir": str(self.run_dir),
            "state": self.phase,
            "stop_reason": self.stop_reason,
            "exit_code": self.exit_code,
            "spawn_order": list(self.spawn_order),
            "standby_pid": self._standby.pid if self._standby is not None else 0,
            "standby_ready": self._standby is not None and self._standby.is_ready,
            "services": {
                st.name: {
                    "type": st.svc.type,
                    "state": st.shown_state,
                    "pid": st.pid,
                    "restarts": st.restarts,
                    "spawns": st.spawn_count,
                    "exit_code": st.exit_code,
                    "reason": st.reason,
                    "spawned_t_ns": st.spawned_ns,
                    "started_t_ns": st.started_ns,
                }
                for st in self.services
            },
        }

    def _flush_status(self) -> None:
        if not self._dirty:
            return
        self._dirty = False
        _write_atomic(self.run_dir / "supervisor.json", msgspec.json.encode(self.status_dict()))
