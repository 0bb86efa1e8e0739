"""Network security: loopback by default, CurveZMQ for everything else, no frames from rogues.

Everything runs on loopback with curve forced on (``force_curve`` / ``CurveKeys.force``), with
real ZeroMQ sockets. Refusals are observed, not waited out: each rogue connection is shown to
fail its handshake through a socket monitor (or to be refused before dialling), and "nothing
delivered" is checked after an authorized peer on the same sockets has received its frames.
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import textwrap
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec
import pytest
import zmq
from zmq.utils.monitor import recv_monitor_message

from protocol import codec
from protocol import frames as f
from services.cli import keys_cmd
from services.runtime.bus import (
    Announcement,
    Bus,
    CurveKeys,
    announce,
    is_loopback_endpoint,
    is_loopback_host,
    read_peers,
)
from services.runtime.config import ConfigError, CurveSpec, NodeSpec
from services.runtime.keys import generate_keypair
from services.supervisor.launch import parse_launch
from services.supervisor.supervisor import build_spec
from tests.helpers import short_run_dir, wait_for

REPO = Path(__file__).resolve().parent.parent
POSE = "creature.pose"
ROGUE_VALUE = 666.0

HANDSHAKE_FAILED: set[int] = {
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL,
    zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL,
    zmq.EVENT_HANDSHAKE_FAILED_AUTH,
}
AUTH_FAILED: set[int] = {zmq.EVENT_HANDSHAKE_FAILED_AUTH}
SUCCEEDED: set[int] = {zmq.EVENT_HANDSHAKE_SUCCEEDED}


# -- fixtures ---------------------------------------------------------------------------------


@pytest.fixture
def tmp() -> Iterator[Path]:
    with short_run_dir() as d:
        yield d


@pytest.fixture
def keys_dir(tmp: Path) -> Path:
    """A key directory with this machine's stack key, and a 'pi' machine authorized in it."""
    d = tmp / "keys"
    generate_keypair(d, "stack")
    pi = generate_keypair(tmp / "pi-keys", "pi")
    (d / "authorized" / "pi.key").write_bytes(pi.public_file.read_bytes())
    return d


def stack_keys(keys_dir: Path, *, force: bool = True) -> CurveKeys:
    return CurveKeys.load(
        CurveSpec(
            server_secret=str(keys_dir / "stack.key_secret"),
            authorized_dir=str(keys_dir / "authorized"),
            server_public=str(keys_dir / "stack.key"),
            force=force,
        )
    )


class Monitor:
    """Collects a socket's monitor events (each with its endpoint) without sleeping blindly."""

    def __init__(self, sock: zmq.Socket) -> None:
        self.sock = sock
        self.mon = sock.get_monitor_socket()
        self.events: list[tuple[int, str]] = []

    def pump(self) -> None:
        while self.mon.poll(0):
            e = recv_monitor_message(self.mon)
            self.events.append((int(e["event"]), e["endpoint"].decode()))

    def saw(self, kinds: set[int], endpoint: str) -> bool:
        self.pump()
        return any(k in kinds and ep == endpoint for k, ep in self.events)

    def wait(self, kinds: set[int], endpoint: str, what: str) -> None:
        wait_for(lambda: self.saw(kinds, endpoint), 5.0, what)

    def close(self) -> None:
        self.sock.disable_monitor()
        self.mon.close(0)


def pose(seq: int, value: float) -> f.CreaturePose:
    return f.CreaturePose(seq=seq, values=[value])


def received_values(bus: Bus, sink: list[float]) -> list[float]:
    for topic, payload in bus.recv_all():
        frame = codec.decode_strict(payload)
        assert topic == POSE and isinstance(frame, f.CreaturePose)
        sink.append(frame.values[0])
    return sink


def rogue_socket(ctx: zmq.Context, kind: int, keypair: tuple[bytes, bytes] | None = None) -> zmq.Socket:
    """A socket written by an attacker: plain, or a CURVE server with its own keypair."""
    s = ctx.socket(kind)
    s.setsockopt(zmq.LINGER, 0)
    if keypair is not None:
        s.setsockopt(zmq.CURVE_SERVER, 1)
        s.setsockopt(zmq.CURVE_PUBLICKEY, keypair[0])
        s.setsockopt(zmq.CURVE_SECRETKEY, keypair[1])
    s.bind("tcp://127.0.0.1:*")
    return s


# -- defaults ---------------------------------------------------------------------------------


def test_default_binds_are_loopback(tmp: Path) -> None:
    from hw.sources.osc import OscOptions
    from services.capture.node import OscConfig
    from services.stage.node import StageConfig
    from services.stage.server import StageServer

    bus = Bus("plain", tmp / "run", [POSE])
    tcp = Bus("plaintcp", tmp / "run", [], transport="tcp")
    try:
        assert bus.endpoint is not None and bus.endpoint.startswith("ipc://")
        assert tcp.endpoint is not None and tcp.endpoint.startswith("tcp://127.0.0.1:")
        # No security configured: both sockets stay on the NULL mechanism, no ZAP domain.
        for s in (bus.pub, bus.sub, tcp.pub):
            assert s is not None and s.getsockopt(zmq.MECHANISM) == zmq.NULL
        assert not bus.secure and bus.pub is not None and bus.pub.getsockopt(zmq.ZAP_DOMAIN) == b""
        # The peer file is exactly what it was before security existed (no curve field).
        raw = (tmp / "run" / "peers" / "plain.json").read_bytes()
        assert raw == msgspec.json.encode({"name": "plain", "endpoint": bus.endpoint, "pid": os.getpid()})
    finally:
        bus.close()
        tcp.close()
    spec = NodeSpec(name="x", type="t", run_dir="")
    assert spec.transport == "ipc" and is_loopback_host(spec.host) and spec.curve is None
    lf = parse_launch('[services.a]\ntype = "test.ticker"\n', Path("defaults.toml"))
    assert lf.curve is None and lf.bind_of("a") == ("ipc", "127.0.0.1", 0)
    assert build_spec(lf, "a", tmp, 1).curve is None
    assert StageConfig().host == "127.0.0.1"
    assert StageServer.__init__.__defaults__ is not None and "127.0.0.1" in StageServer.__init__.__defaults__
    assert OscOptions().host == "127.0.0.1" and OscConfig().host == "127.0.0.1"


@pytest.mark.parametrize(
    ("endpoint", "loopback"),
    [
        ("ipc:///tmp/x.sock", True),
        ("tcp://127.0.0.1:5601", True),
        ("tcp://127.8.0.3:*", True),
        ("tcp://localhost:5601", True),
        ("tcp://[::1]:5601", True),
        ("tcp://0.0.0.0:5601", False),
        ("tcp://*:5601", False),
        ("tcp://192.168.1.20:5601", False),
        ("tcp://eth0:5601", False),
        ("tcp://puppet-pi.local:5601", False),
        ("tcp://127.0.0.1;10.0.0.2:5601", False),  # source;destination: goes to 10.0.0.2
        ("pgm://10.0.0.1;239.0.0.1:5555", False),
        ("garbage", False),
    ],
)
def test_loopback_classification(endpoint: str, loopback: bool) -> None:
    assert is_loopback_endpoint(endpoint) is loopback


# -- refusals at load -------------------------------------------------------------------------

_TICKER = '[services.a]\ntype = "test.ticker"\n'


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        (
            _TICKER + 'host = "0.0.0.0"\nport = 5601\n',
            ["[services.a]", "'0.0.0.0'", "not loopback", "requires CurveZMQ", "puppet keys generate", "docs/network.md"],
        ),
        (
            '[bus]\ntransport = "tcp"\nhost = "192.168.1.20"\n' + _TICKER,
            ["[bus]", "'192.168.1.20'", "not loopback", "requires CurveZMQ"],
        ),
        (
            '[bus]\nstatic_peers = ["tcp://192.168.1.30:5601"]\n' + _TICKER,
            ["[bus] static_peers", "tcp://192.168.1.30:5601", "not loopback", "inject", "CurveZMQ"],
        ),
        (
            _TICKER + 'connect = ["tcp://puppet-pi.local:5601"]\n',
            ["[services.a] connect", "tcp://puppet-pi.local:5601", "CurveZMQ"],
        ),
        ("[bus]\nforce_curve = true\n" + _TICKER, ["force_curve needs curve keys"]),
    ],
)
def test_non_loopback_without_keys_is_refused_at_load(text: str, needles: list[str]) -> None:
    with pytest.raises(ConfigError) as err:
        parse_launch(text, Path("net.toml"))
    for n in needles:
        assert n in str(err.value), f"{n!r} not in: {err.value}"


def test_bus_refuses_non_loopback_without_keys(tmp: Path) -> None:
    # The same rule holds below the launch loader: nothing binds or dials the network plainly.
    with pytest.raises(ConfigError, match="refusing to bind tcp://0.0.0.0:.*not loopback"):
        Bus("exposed", tmp / "run", [], transport="tcp", host="0.0.0.0")
    assert read_peers(tmp / "run") == []  # nothing was announced
    with pytest.raises(ConfigError, match="refusing to subscribe to tcp://10.9.8.7:5601"):
        Bus("reader", tmp / "run", [POSE], publish=False, static_peers=["tcp://10.9.8.7:5601"])


def _pc_launch(keys: Path, extra: str = "", curve_extra: str = "") -> str:
    """The PC half of the docs' example: blend-like publisher exposed, reading the Pi."""
    return textwrap.dedent(
        f"""
        [bus]
        static_peers = ["tcp://192.168.1.30:5701"]
        [bus.curve]
        server_secret = "{keys}/stack.key_secret"
        authorized_dir = "{keys}/authorized"
        server_public = "{keys}/authorized/pi.key"
        {curve_extra}
        [services.a]
        type = "test.ticker"
        host = "0.0.0.0"
        port = 5601
        [services.b]
        type = "test.sink"
        connect = ["tcp://192.168.1.31:5801"]
        """
    ) + extra


def test_multi_machine_launch_builds_secured_specs(tmp: Path, keys_dir: Path) -> None:
    # Paths relative to the launch file resolve against its directory.
    lf = parse_launch(_pc_launch(Path("keys")), tmp / "pc.toml")
    assert lf.curve is not None and lf.curve.server_secret == str(keys_dir / "stack.key_secret")
    a = build_spec(lf, "a", tmp / "run", 1)
    assert (a.transport, a.host, a.port) == ("tcp", "0.0.0.0", 5601)
    assert a.static_peers == ["tcp://192.168.1.30:5701"] and a.curve == lf.curve
    b = build_spec(lf, "b", tmp / "run", 1)
    assert (b.transport, b.host, b.port) == ("ipc", "127.0.0.1", 0)
    assert b.static_peers == ["tcp://192.168.1.30:5701", "tcp://192.168.1.31:5801"]
    keys = CurveKeys.load(lf.curve)
    pi_public = (keys_dir / "authorized" / "pi.key").read_text()
    assert keys.default_server_key is not None and keys.default_server_key.decode() in pi_public
    assert keys.client_public == keys.server_public and keys.client_public in keys.authorized
    assert keys.default_server_key in keys.authorized  # the Pi may read the PC's publishers


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (lambda t: t.replace("port = 5601\n", ""), "give it a fixed port"),
        (lambda t: t.replace('server_public = "', 'unused = "'), "unknown key 'unused'"),
        (lambda t: t.replace('server_public = "', '# "'), "needs the publisher's public key"),
        (lambda t: t.replace("stack.key_secret", "missing.key_secret"), "does not exist"),
        (lambda t: t.replace("stack.key_secret", "stack.key"), "holds no secret key"),
        (
            lambda t: t.replace("[services.b]", '[bus.curve.peer_public]\n"tcp://10.0.0.9:1" = "keys/stack.key"\n[services.b]'),
            "neither a static peer",
        ),
    ],
)
def test_bad_curve_configs_are_refused(tmp: Path, keys_dir: Path, change: Any, needle: str) -> None:
    with pytest.raises(ConfigError, match=None) as err:
        parse_launch(change(_pc_launch(Path("keys"))), tmp / "pc.toml")
    assert needle in str(err.value)


def test_readable_secret_is_refused(tmp: Path, keys_dir: Path) -> None:
    os.chmod(keys_dir / "stack.key_secret", 0o644)
    with pytest.raises(ConfigError, match=r"readable by others \(mode 0644\).*chmod 600"):
        parse_launch(_pc_launch(Path("keys")), tmp / "pc.toml")


# -- puppet keys ------------------------------------------------------------------------------


def _puppet_keys(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    import argparse

    parser = argparse.ArgumentParser(prog="puppet")
    keys_cmd.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    code = args.func(args)
    return code, capsys.readouterr().out


def test_puppet_keys_generate_and_list(tmp: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp / "k"
    code, out = _puppet_keys(["keys", "generate", "--dir", str(d), "--name", "pc"], capsys)
    assert code == 0
    secret, public = d / "pc.key_secret", d / "pc.key"
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    assert stat.S_IMODE(public.stat().st_mode) == 0o644
    assert stat.S_IMODE(d.stat().st_mode) == 0o700 and (d / "authorized").is_dir()
    pub, sec = zmq.auth.load_certificate(secret)
    assert sec is not None and zmq.curve_public(sec) == pub  # a real, matching keypair
    assert zmq.auth.load_certificate(public) == (pub, None)  # the public file holds no secret
    assert pub.decode() in out
    # The launch loader takes the generated files as they are.
    CurveKeys.load(CurveSpec(server_secret=str(secret), authorized_dir=str(d / "authorized")))

    code, _ = _puppet_keys(["keys", "generate", "--dir", str(d), "--name", "pc"], capsys)
    assert code == 1 and zmq.auth.load_certificate(secret) == (pub, sec)  # not overwritten
    code, _ = _puppet_keys(["keys", "generate", "--dir", str(d), "--name", "pc", "--force"], capsys)
    assert code == 0 and zmq.auth.load_certificate(secret)[0] != pub
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600

    other = generate_keypair(tmp / "elsewhere", "pi")
    (d / "authorized" / "pi.key").write_bytes(other.public_file.read_bytes())
    code, out = _puppet_keys(["keys", "list", "--dir", str(d)], capsys)
    assert code == 0
    lines = [ln.split() for ln in out.splitlines()[1:]]
    assert [ln[0] for ln in lines] == ["pc", "authorized/pi"]
    assert lines[1][-1] == other.public_key
    os.chmod(secret, 0o640)
    code, out = _puppet_keys(["keys", "list", "--dir", str(d)], capsys)
    assert code == 1 and "SECRET READABLE BY OTHERS" in out


# -- curve on the wire ------------------------------------------------------------------------


@pytest.mark.parametrize("transport", ["ipc", "tcp"])
def test_authorized_subscriber_receives_over_curve(tmp: Path, keys_dir: Path, transport: str) -> None:
    keys = stack_keys(keys_dir)
    pub = Bus("pub", tmp / "run", [], transport=transport, curve=keys)
    sub = Bus("sub", tmp / "run", [POSE], publish=False, curve=keys)
    try:
        assert pub.secure and pub.pub is not None and pub.pub.getsockopt(zmq.MECHANISM) == zmq.CURVE
        (ann,) = read_peers(tmp / "run")
        assert ann.curve_public == keys.server_public.decode()  # type: ignore[union-attr]
        assert pub.wait_for_subscribers({POSE: 1}, 5.0) == {}
        got: list[float] = []
        for i in range(20):
            pub.publish(POSE, pose(i, float(i)))
        wait_for(lambda: len(received_values(sub, got)) == 20, 5.0, "20 frames over CURVE")
        assert got == [float(i) for i in range(20)]
        assert pub.auth_denied == 0
    finally:
        sub.close()
        pub.close()


def test_publisher_without_the_keys_cannot_inject_poses(tmp: Path, keys_dir: Path) -> None:
    """A secured service never takes frames from a publisher lacking the stack's keys."""
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context.instance()
    keys = stack_keys(keys_dir)
    run = tmp / "run"
    rogue_pair = zmq.curve_keypair()
    # Rogues on the network side: a plain PUB, and a CURVE server with its own keypair.
    plain = rogue_socket(ctx, zmq.PUB)
    fake = rogue_socket(ctx, zmq.PUB, rogue_pair)
    plain_ep = plain.getsockopt_string(zmq.LAST_ENDPOINT)
    fake_ep = fake.getsockopt_string(zmq.LAST_ENDPOINT)
    # Rogues that also forge peer files in the run dir: plainly, and with their own key.
    announce(run, "rogue-plain", plain_ep)
    announce(run, "rogue-fake", fake_ep, rogue_pair[0].decode())
    legit = Bus("legit", run, [], curve=keys)
    sub = Bus("servo", run, [POSE], publish=False, curve=keys)
    mon = Monitor(sub.sub)
    try:
        # Forged announcements are refused before anything is dialled...
        assert set(sub.refused) == {plain_ep, fake_ep}
        assert "plain endpoint" in sub.refused[plain_ep]
        assert "does not trust" in sub.refused[fake_ep]
        assert sub.connected == {legit.endpoint}
        # ...and dialled on purpose (a static peer pointing at them), the handshake fails.
        sub.connect(plain_ep)
        sub.connect(fake_ep)
        mon.wait(HANDSHAKE_FAILED, plain_ep, "CURVE client vs plain rogue: handshake failure")
        mon.wait(HANDSHAKE_FAILED, fake_ep, "CURVE client vs rogue key: handshake failure")
        assert not mon.saw(SUCCEEDED, plain_ep)
        assert not mon.saw(SUCCEEDED, fake_ep)
        assert legit.wait_for_subscribers({POSE: 1}, 5.0) == {}
        # Every rogue sends poses all along; the legit publisher sends 50.
        got: list[float] = []
        for i in range(50):
            for s in (plain, fake):
                s.send_multipart([POSE.encode(), codec.encode(pose(i, ROGUE_VALUE))])
            legit.publish(POSE, pose(i, float(i)))
        wait_for(lambda: len(received_values(sub, got)) >= 50, 5.0, "the legit frames")
        for s in (plain, fake):
            s.send_multipart([POSE.encode(), codec.encode(pose(99, ROGUE_VALUE))])
        legit.publish(POSE, pose(50, 50.0))
        wait_for(lambda: 50.0 in received_values(sub, got), 5.0, "the last legit frame")
        assert got == [float(i) for i in range(51)]  # all legit, in order, nothing injected
    finally:
        mon.close()
        sub.close()
        legit.close()
        plain.close(0)
        fake.close(0)


def test_subscriber_without_an_authorized_key_cannot_read(tmp: Path, keys_dir: Path) -> None:
    """A secured XPUB serves authorized client keys only (own key and authorized_dir)."""
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context.instance()
    keys = stack_keys(keys_dir)
    pub = Bus("blend", tmp / "run", [], transport="tcp", curve=keys)
    assert pub.endpoint is not None
    # The Pi's key is in authorized/: a machine allowed to read.
    pi_keys = CurveKeys.load(
        CurveSpec(client_secret=str(tmp / "pi-keys" / "pi.key_secret"), server_public=str(keys_dir / "stack.key"), force=True)
    )
    pi = Bus("pi-servo", None, [POSE], publish=False, static_peers=[pub.endpoint], curve=pi_keys)
    # Rogue readers: plain, and CURVE with the (public) server key but an unauthorized keypair.
    plain = ctx.socket(zmq.SUB)
    rogue = ctx.socket(zmq.SUB)
    rogue_pub, rogue_sec = zmq.curve_keypair()
    rogue.setsockopt(zmq.CURVE_PUBLICKEY, rogue_pub)
    rogue.setsockopt(zmq.CURVE_SECRETKEY, rogue_sec)
    rogue.setsockopt(zmq.CURVE_SERVERKEY, keys.server_public)  # type: ignore[arg-type]
    mons = []
    try:
        for s in (plain, rogue):
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.SUBSCRIBE, b"")
            mons.append(Monitor(s))
            s.connect(pub.endpoint)
        mons[0].wait(HANDSHAKE_FAILED, pub.endpoint, "plain SUB vs CURVE XPUB: handshake failure")
        mons[1].wait(AUTH_FAILED, pub.endpoint, "unauthorized key: ZAP refusal")
        assert pub.auth_denied >= 1
        assert pub.wait_for_subscribers({POSE: 1}, 5.0) == {}
        got: list[float] = []
        for i in range(30):
            pub.publish(POSE, pose(i, float(i)))
        wait_for(lambda: len(received_values(pi, got)) == 30, 5.0, "the authorized Pi's frames")
        pub.poll_subscriptions()
        assert pub.sub_counts[POSE] == 1  # only the Pi ever subscribed
        for s in (plain, rogue):
            with pytest.raises(zmq.Again):
                s.recv_multipart(zmq.NOBLOCK)
    finally:
        for m in mons:
            m.close()
        plain.close(0)
        rogue.close(0)
        pi.close()
        pub.close()


def test_one_subscriber_mixes_plain_loopback_and_curve_peers(tmp: Path, keys_dir: Path) -> None:
    # Not forced: a local plain publisher (e.g. `puppet servo estop`) and a secured one both reach
    # a service whose SUB holds a plain and a CURVE connection side by side.
    keys = stack_keys(keys_dir, force=False)
    local = Bus("estop", tmp / "run", [])
    exposed = Bus("blend", tmp / "run", [], transport="tcp", host="0.0.0.0", curve=keys)
    sub = Bus("servo", tmp / "run", [POSE], publish=False, curve=keys)
    try:
        assert not local.secure and exposed.secure and sub.refused == {}
        for p in (local, exposed):
            assert p.wait_for_subscribers({POSE: 1}, 5.0) == {}
        local.publish(POSE, pose(0, 1.0))
        exposed.publish(POSE, pose(0, 2.0))
        got: list[float] = []
        wait_for(lambda: sorted(received_values(sub, got)) == [1.0, 2.0], 5.0, "both frames")
    finally:
        sub.close()
        exposed.close()
        local.close()


# -- a whole stack with curve forced ----------------------------------------------------------


def test_forced_curve_stack_runs_end_to_end(tmp: Path, keys_dir: Path) -> None:
    """Supervisor, ticker (tcp) and sink (ipc) all on CURVE: heartbeats and every frame pass."""
    seqs = tmp / "seqs.txt"
    n = 100
    launch = tmp / "secure.toml"
    launch.write_text(
        textwrap.dedent(
            f"""
            [launch]
            heartbeat_s = 0.2
            heartbeat_timeout_s = 1.0
            start_timeout_s = 5.0
            stop_timeout_s = 2.0
            wait_subscribers_s = 2.0
            [bus]
            force_curve = true
            curve = {{ server_secret = "keys/stack.key_secret", authorized_dir = "keys/authorized" }}
            [services.sink]
            type = "test.sink"
            on_exit = "shutdown"
            config = {{ file = "{seqs}", count = {n} }}
            [services.ticker]
            type = "test.ticker"
            after = ["sink"]
            host = "127.0.0.1"
            config = {{ rate_hz = 400, count = {n} }}
            """
        )
    )
    env = dict(os.environ, PUPPET_RUN_BASE=str(tmp / "run"))
    env.pop("PUPPET_CURVE_SECRET", None)
    proc = subprocess.run(
        [sys.executable, "-m", "services.supervisor", str(launch), "--no-table"],
        check=False,
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert [int(x) for x in seqs.read_text().split()] == list(range(n))
    spec = msgspec.json.decode((tmp / "run" / "secure" / "specs" / "ticker.json").read_bytes(), type=NodeSpec)
    assert spec.transport == "tcp" and spec.curve is not None and spec.curve.force
    assert "refused" not in proc.stderr and "not subscribing" not in proc.stderr


def test_announcement_round_trip_keeps_old_files_readable(tmp: Path) -> None:
    # Peer files written before security existed still decode (curve_public defaults to "").
    (tmp / "peers").mkdir()
    (tmp / "peers" / "old.json").write_bytes(b'{"name":"old","endpoint":"ipc:///x","pid":1}')
    assert read_peers(tmp) == [Announcement("old", "ipc:///x", 1, "")]


def test_zap_handler_start_waits_for_the_address_its_predecessor_still_holds() -> None:
    # libzmq frees inproc://zeromq.zap.01 only once the previous handler's socket is really
    # closed; a new handler on the same context must wait for that, not fail (seen in CI).
    from zmq.auth.thread import ThreadAuthenticator

    from services.runtime.bus import _Zap

    ctx = zmq.Context()
    old = ctx.socket(zmq.REP)
    old.bind("inproc://zeromq.zap.01")
    auth = ThreadAuthenticator(ctx)
    try:
        with pytest.raises(zmq.ZMQError) as err:
            _Zap._start(auth, timeout_s=0.05)  # still taken: a clear error after the bound
        assert err.value.errno == zmq.EADDRINUSE and auth.zap_socket is None
        # The predecessor goes away while the start is waiting: it binds then.
        closer = threading.Timer(0.05, lambda: old.close(linger=0))
        closer.start()
        _Zap._start(auth, timeout_s=5.0)
        closer.join()
        assert old.closed and auth.is_alive()
    finally:
        auth.stop()
        ctx.term()  # would hang on a socket left open by a failed attempt


# -- the E-stop on a secured stack (issue 17 item 3) ----------------------------------------------


def _estop(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli.main", "servo", "estop", "--run", "secure", *args],
        check=False, cwd=REPO, env=env, capture_output=True, text=True, timeout=60,
    )


def test_estop_reaches_a_force_curve_servo_and_is_acknowledged(tmp: Path, keys_dir: Path) -> None:
    """A servo on a ``force_curve`` stack subscribes only to CURVE publishers: the E-stop must be
    one (with the stack's keys), and the command reports the servo's acknowledgement."""
    launch = tmp / "secure.toml"
    launch.write_text(
        textwrap.dedent(
            """
            [launch]
            heartbeat_s = 0.2
            heartbeat_timeout_s = 2.0
            start_timeout_s = 15.0
            stop_timeout_s = 6.0
            wait_subscribers_s = 2.0
            warm_standby = false
            [bus]
            force_curve = true
            curve = { server_secret = "keys/stack.key_secret", authorized_dir = "keys/authorized" }
            [services.servo]
            type = "servo"
            config = { fakebus = 12 }
            """
        )
    )
    env = dict(os.environ, PUPPET_RUN_BASE=str(tmp / "run"))
    env.pop("PUPPET_CURVE_SECRET", None)
    sup = subprocess.Popen(
        [sys.executable, "-m", "services.supervisor", str(launch), "--no-table"],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    status = tmp / "run" / "secure" / "supervisor.json"

    def servo_state() -> str:
        try:
            return str(msgspec.json.decode(status.read_bytes())["services"]["servo"]["state"])
        except (OSError, ValueError, KeyError, TypeError):
            return ""

    try:
        wait_for(lambda: servo_state() == "running", 30.0, "the servo running")
        res = _estop(env, "--reason", "test")
        assert res.returncode == 0, res.stderr
        assert "E-stop engaged (acknowledged by servo.state; over CurveZMQ" in res.stdout, res.stdout
        res = _estop(env, "--release")
        assert res.returncode == 0 and "E-stop released" in res.stdout, res.stderr
        # with the keys gone (no readable specs, no $PUPPET_CURVE_SECRET), never a silent failure
        for p in (tmp / "run" / "secure" / "specs").glob("*.json"):
            p.rename(p.with_suffix(".hidden"))
        res = _estop(env, "--timeout", "1")
        assert res.returncode != 0
        assert "secured with CurveZMQ" in res.stderr and "PUPPET_CURVE_SECRET" in res.stderr, res.stderr
        # ... and with the machine's stack key in the environment it works again
        res = _estop(dict(env, PUPPET_CURVE_SECRET=str(keys_dir / "stack.key_secret")))
        assert res.returncode == 0 and "E-stop engaged" in res.stdout, res.stderr
    finally:
        sup.terminate()
        try:
            sup.wait(30)
        except subprocess.TimeoutExpired:
            sup.kill()


def test_estop_without_a_servo_fails_loudly(tmp: Path) -> None:
    launch = tmp / "secure.toml"  # the name gives the stack name "secure"
    launch.write_text('[launch]\nwait_subscribers_s = 2.0\n[services.tick]\ntype = "test.ticker"\n')
    env = dict(os.environ, PUPPET_RUN_BASE=str(tmp / "run"))
    sup = subprocess.Popen([sys.executable, "-m", "services.supervisor", str(launch), "--no-table"],
                           cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: (tmp / "run" / "secure" / "peers" / "tick.json").exists(), 20.0, "the stack")
        res = _estop(env, "--timeout", "0.5")
        assert res.returncode == 1
        assert "NOT delivered: no servo service subscribes to sys.estop" in res.stderr, res.stderr
    finally:
        sup.terminate()
        sup.wait(30)
