"""The stage service: the creature on screen, live, in any browser (three.js over WebSocket).

Serves (``http://host:port/``):

- ``/``: the page (``services/stage/web/index.html`` + ``stage.js``; three.js from
  ``services/stage/web/node_modules``, installed by ``npm ci --prefix services/stage/web``; the
  page's query options are documented in ``stage.js``);
- ``/creature.glb``: the creature's skinned mesh, written once at start by
  :func:`puppetry.rig.gltf.save_creature_glb` from the built-in creature or a given ``.glb`` +
  sidecar, and kept in memory;
- ``/creature.json``: :func:`describe` (joints with their exact rest transforms, DOFs with joint,
  axis, kind and rest, and where each DOF's value sits in a pose vector);
- ``/clips/<name>.json``: a creature clip's DOF values (creature DOF order) for the page's
  ``stage.playClip`` (design sessions);
- ``/ws``: the relay (below); ``/api/stats``: relay counters; ``POST /api/control``: a control
  message ``{"op": ...}`` forwarded to every page (``play_clip``, ``stop_clip``, ``countdown``,
  ``prompt``, ``live``); ``/api/events?since=N``: events the pages reported (clip started ...);
  ``POST /api/camera``: the webcam's thumbnail and 2-D landmarks while a page shows them
  (``?camera=1``, key ``v``; :mod:`services.stage.camera`).

Relay: ``creature.pose``, ``capture.skeleton`` and ``classify.state`` (in ``namespace``) go to
every WebSocket client newest-only: per client only the latest frame per topic waits, so a slow
or stalled browser never backs up the pipeline (threading model: ``services.stage.server``).
Messages are JSON text (``/ws``) or msgpack binary (``/ws?format=msgpack``), one map each:

- ``{"type": "hello", "client", "server_ns", "format", "creature", "dof_set", "topics"}`` first;
- ``{"type": "frame", "topic", "rx_ns", "relay_ns", "lat_ms", "frame": {...}}`` per frame, the
  frame being the bus frame's own map (``kind``, ``seq``, ``t_ns``, ``src_t_ns``, fields);
- ``{"type": "pong", "t", "server_ns"}`` answering the page's ``{"type": "ping", "t"}``;
- ``{"type": "control", "op", ...}`` from ``POST /api/control``.

Latency: the browser cannot read CLOCK_MONOTONIC, so the stage stamps ``rx_ns`` and
``relay_ns`` with its own and the page estimates the offset between its ``performance.now()`` and
the stage's clock with a ping/pong handshake (NTP-style, keeping the lowest-round-trip sample;
error at most half that round trip, well under a millisecond on one machine). The page's latency
is then ``performance.now() + offset - src_t_ns`` when the pose is applied: the true end-to-end
figure, capture to pixels-about-to-be-drawn, relay delay included. ``lat_ms`` (service side) is
shown beside it.

A pose whose ``dof_set`` differs from the stage's (another rig) is dropped and counted.

One creature per stage service: a stack that drives several creatures (one pipeline per
``namespace``) runs one stage service per creature, each on its own ``port``
(``launch/two-creatures.toml``). The stages of a stack find each other in the run directory:
each writes ``stage-<name>.url`` (its URL) and ``stage-<name>.json`` (name, creature, DOF set,
URL, pid; both mode 0600, removed at close) beside ``stage.url``, which the first stage to start
keeps (one stage: as before). ``GET /api/stages`` lists the stages whose process is alive
(:func:`list_stages`), and the page shows a creature selector (key ``c`` cycles) when there is
more than one; choosing opens the other stage's URL with the page's query options.
"""

from __future__ import annotations

import json
import logging
import os
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Annotated, Any

import msgspec
import numpy as np

from protocol import frames as f
from protocol.topics import with_namespace
from puppetry.rig.dofs import dof_set_id
from puppetry.rig.model import Creature
from services.runtime.node import Declaration, Node, Outputs
from services.runtime.paths import pid_alive, write_private
from services.stage.camera import CameraView
from services.stage.server import StageAssets, StageServer

log = logging.getLogger("services.stage")

WEB_DIR = Path(__file__).resolve().parent / "web"
#: The topics relayed (base names; the namespace is prefixed).
RELAYED = ("creature.pose", "capture.skeleton", "classify.state")
#: File in the run directory holding the URL actually served (by the first stage to start).
URL_FILE = "stage.url"
#: Per-service files in the run directory: ``stage-<name>.url`` and ``stage-<name>.json``.
STAGE_PREFIX = "stage-"


def _safe_name(name: str) -> str:
    """A service name as a file-name part (launch names are plain; anything else is replaced)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name) or "_"


def list_stages(run_dir: Path) -> list[dict[str, Any]]:
    """The stage services of the stack in ``run_dir`` that are up, by name.

    Read from their ``stage-<name>.json`` records; a record whose process is gone (a stage
    that was killed) is left out. Each entry: ``name``, ``creature``, ``dof_set``, ``url`` (with
    the access token when the stage has one), ``host`` (its bind address), ``pid``.
    """
    out = []
    for path in sorted(Path(run_dir).glob(f"{STAGE_PREFIX}*.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if not isinstance(rec, dict) or not isinstance(rec.get("url"), str) or not pid_alive(int(rec.get("pid", 0))):
            continue
        out.append({k: rec.get(k, "") for k in ("name", "creature", "dof_set", "url", "host", "pid")})
    return sorted(out, key=lambda r: str(r["name"]))


class StageConfig(msgspec.Struct, forbid_unknown_fields=True):
    """``[services.<name>.config]`` of a stage service.

    ``creature`` is a built-in creature name or a ``.glb`` path (with ``sidecar``, default the
    same stem ``.toml``); ``profile`` gives the pose DOF order and ``dof_set`` and names the
    creature when ``creature`` is empty. One of the two is needed. ``port`` 0 picks a free port;
    the URL is written to ``<run_dir>/stage-<name>.url`` and, by the first stage of the stack to
    start, ``<run_dir>/stage.url`` (or ``url_file``; mode 0600), and logged either way.

    Access (docs/security.md): pages from other origins are refused (``allowed_origins`` adds
    some), POSTs must be JSON, a loopback stage answers only to loopback host names. A ``host``
    beyond loopback needs ``allow_remote = true`` and then every request the access token
    (``token``, or a random one per start), given once as ``?token=...`` in the printed URL.
    """

    creature: str = ""
    sidecar: str = ""
    profile: str = ""
    host: str = "127.0.0.1"
    port: Annotated[int, msgspec.Meta(ge=0, le=65535)] = 8470
    namespace: str = ""
    url_file: str = ""
    stall_timeout_s: float = 10.0  # a client whose socket has not drained this long is dropped
    sndbuf_bytes: int = 65536  # per-client kernel send buffer (bounds a slow client's staleness)
    #: Origins (``http://host:port``) whose pages may use the stage besides its own.
    allowed_origins: list[str] = msgspec.field(default_factory=list)
    #: Opt-in to a non-loopback ``host``; every request then needs the access token.
    allow_remote: bool = False
    #: The access token (empty: a random one per start when ``allow_remote``).
    token: str = ""


def resolve_creature(ref: str, sidecar: str = "") -> Creature:
    """A built-in creature by name, or a ``.glb``/``.gltf`` path with its sidecar."""
    from puppetry.creatures import NAMES, load_creature

    if ref in NAMES:
        return load_creature(ref)
    p = Path(ref)
    if p.suffix.lower() in (".glb", ".gltf"):
        if not p.exists():
            raise FileNotFoundError(f"stage: creature file {ref} does not exist")
        from puppetry.rig.sidecar import load_creature as load_glb

        return load_glb(p, sidecar or None)
    raise ValueError(
        f"stage: creature {ref!r} is neither a built-in creature ({', '.join(NAMES)}) nor a .glb path"
    )


def describe(creature: Creature, pose_dofs: list[str], dof_set: str) -> dict[str, Any]:
    """The page's rig description: how to turn a pose vector into bone transforms.

    ``joints[k]`` is glTF node/skin joint ``k`` of ``/creature.glb`` with its exact float64 rest
    local matrix (column-major, as three.js ``Matrix4.fromArray`` reads). ``dofs`` are in the
    creature's DOF order, the order :meth:`Creature.local_transforms` composes them in: a joint's
    local transform is ``rest_local @ D_1 @ D_2 ...`` over its DOFs, ``D`` a rotation about the
    unit ``axis`` by ``value - rest`` (``rot``) or a translation by ``(value - rest) * axis``
    (``trans``, axis as given). ``pose_index`` is the DOF's position in a pose frame's
    ``values`` (-1: not in the pose; it stays at rest).
    """
    index = {n: i for i, n in enumerate(pose_dofs)}
    rig = creature.rig
    rest_v = creature.mesh.vertices
    return {
        "creature": creature.name,
        "dof_set": dof_set,
        "pose_dofs": list(pose_dofs),
        "joints": [
            {
                "name": rig.joint_names[k],
                "parent": int(rig.parents[k]),
                "rest_local": [float(x) for x in np.asarray(rig.rest_local[k]).T.reshape(-1)],
            }
            for k in range(rig.num_joints)
        ],
        "dofs": [
            {
                "name": d.name,
                "joint": d.joint,
                "joint_index": rig.index(d.joint),
                "kind": d.kind,
                "axis": [float(a) for a in d.axis],
                "rest": float(d.rest),
                "lower": float(d.lower),
                "upper": float(d.upper),
                "pose_index": index.get(d.name, -1),
            }
            for d in creature.dofs
        ],
        "bounds": {
            "min": [float(x) for x in rest_v.min(axis=0)],
            "max": [float(x) for x in rest_v.max(axis=0)],
        },
        "ground_contact": bool(creature.ground_contact),
        "clips": [
            {"name": c.name, "role": c.role, "fps": float(c.fps), "frames": c.num_frames} for c in creature.clips
        ],
    }


def build_assets(config: StageConfig) -> tuple[StageAssets, str, int]:
    """Load the creature (and profile), write its .glb, describe it; returns the assets, the
    DOF-set id and the number of pose values expected."""
    profile = None
    if config.profile:
        from puppetry.profile import load_profile

        profile = load_profile(config.profile)
    ref = config.creature or (profile.creature if profile is not None else "")
    if not ref:
        raise ValueError("stage: set `creature` (a built-in name or a .glb) or `profile`")
    creature = resolve_creature(ref, config.sidecar)
    if profile is not None:
        missing = [n for n in profile.dof_names if n not in creature.dof_names]
        if missing:
            raise ValueError(
                f"stage: profile {config.profile} has DOFs the creature {creature.name!r} lacks: "
                f"{', '.join(missing)}"
            )
        pose_dofs, dof_set = list(profile.dof_names), profile.dof_set
    else:
        pose_dofs = creature.dof_names
        dof_set = dof_set_id(creature.name, pose_dofs)
    from puppetry.rig.gltf import save_creature_glb

    # Clips travel as DOF values (/clips/...), which the page applies exactly like live poses;
    # the .glb carries the mesh and rig only and stays small.
    with tempfile.TemporaryDirectory(prefix="stage-") as tmp:
        glb = save_creature_glb(creature, Path(tmp) / "creature.glb", clips=[]).read_bytes()
    three = WEB_DIR / "node_modules" / "three"
    if not (three / "build" / "three.module.js").exists():
        log.error(
            "three.js is not installed (%s missing): run `npm ci --prefix services/stage/web`; "
            "the page answers with these instructions until then", three / "build" / "three.module.js",
        )
    clips = {
        c.name: {"name": c.name, "role": c.role, "fps": float(c.fps), "values": np.asarray(c.values).tolist()}
        for c in creature.clips
    }
    assets = StageAssets(
        web_dir=WEB_DIR,
        three_dir=three if (three / "build" / "three.module.js").exists() else None,
        glb=glb,
        description=describe(creature, pose_dofs, dof_set),
        clips=clips,
        hello={"creature": creature.name, "dof_set": dof_set, "topics": list(RELAYED)},
    )
    return assets, dof_set, len(pose_dofs)


class StageNode(Node):
    """Bus side of the stage: validates and hands frames to :class:`StageServer`."""

    Config = StageConfig

    def __init__(self, name: str, config: StageConfig, launch_text: str = "") -> None:
        super().__init__(name, config, launch_text)
        self.topics = {with_namespace(config.namespace, t): t for t in RELAYED}
        self.server: StageServer | None = None
        self.dof_set = ""
        self.num_values = 0
        self.wrong_rig = 0
        self.url = ""

    @classmethod
    def declare(cls, config: StageConfig) -> Declaration:
        return Declaration(inputs={t: "latest" for t in (with_namespace(config.namespace, b) for b in RELAYED)})

    def _run_dir(self) -> Path | None:
        # The run directory: given to nodes by build_node when it sets `run_dir`; otherwise the
        # supervisor's default location for this stack's name.
        run_dir = getattr(self, "run_dir", "") or ""
        if run_dir:
            return Path(run_dir)
        if self.run_name:
            from services.runtime.paths import run_dir as default_run_dir

            d = default_run_dir(self.run_name)
            if d.is_dir():
                return d
        return None

    def _url_path(self) -> Path | None:
        if self.config.url_file:
            return Path(self.config.url_file)
        d = self._run_dir()
        return d / URL_FILE if d is not None else None

    def _own_files(self) -> tuple[Path, Path] | None:
        d = self._run_dir()
        if d is None:
            return None
        stem = STAGE_PREFIX + _safe_name(self.name)
        return d / f"{stem}.url", d / f"{stem}.json"

    def _write_url_files(self, creature: str) -> None:
        own = self._own_files()
        if own is not None:
            record = {
                "name": self.name, "creature": creature, "dof_set": self.dof_set, "url": self.url,
                "host": self.config.host, "pid": os.getpid(),
            }
            write_private(own[0], (self.url + "\n").encode())
            write_private(own[1], (json.dumps(record) + "\n").encode())
        path = self._url_path()
        if path is None:
            return
        if self.config.url_file:
            write_private(path, (self.url + "\n").encode())  # 0600: the URL may hold the token
            return
        # stage.url belongs to the first stage of the stack to start: create it only if it is
        # missing (os.link fails on an existing name: two stages starting together cannot both
        # win), or take it over from a stage that is no longer up.
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(self.url + "\n")
        try:
            os.link(tmp, path)
        except FileExistsError:
            try:
                current = path.read_text().strip()
            except OSError:
                current = ""
            others = {r["url"] for r in list_stages(path.parent) if r["name"] != self.name}
            if current not in others:
                os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)

    def start(self, now_ns: int) -> Outputs:
        t0 = time.monotonic()
        assets, self.dof_set, self.num_values = build_assets(self.config)
        run_dir = self._run_dir()
        self.server = StageServer(
            assets,
            name=self.name,
            peers=(lambda: list_stages(run_dir)) if run_dir is not None else None,
            host=self.config.host,
            port=self.config.port,
            stall_timeout_s=self.config.stall_timeout_s,
            sndbuf_bytes=self.config.sndbuf_bytes,
            allowed_origins=self.config.allowed_origins,
            allow_remote=self.config.allow_remote,
            token=self.config.token,
            camera=CameraView(run_dir, self.config.namespace) if run_dir is not None else None,
        )
        self.url = self.server.start()
        self._write_url_files(str(assets.hello["creature"]))
        log.info(
            "stage for %s (%d DOFs, %s) at %s (ready in %.2f s)",
            assets.hello["creature"], self.num_values, self.dof_set, self.url, time.monotonic() - t0,
        )
        print(f"stage: {self.url}", file=sys.stdout, flush=True)
        return None

    def on_frame(self, topic: str, frame: f.Frame, now_ns: int) -> Outputs:
        base = self.topics.get(topic)
        if base is None or self.server is None:
            return None
        if isinstance(frame, f.CreaturePose) and (
            frame.dof_set != self.dof_set or len(frame.values) != self.num_values
        ):
            self.wrong_rig += 1
            if self.wrong_rig in (1, 10, 100) or self.wrong_rig % 1000 == 0:
                log.warning(
                    "pose for DOF set %r (%d values) does not match the stage's %r (%d): dropped "
                    "(%d so far); give the stage the profile the blend service uses",
                    frame.dof_set, len(frame.values), self.dof_set, self.num_values, self.wrong_rig,
                )
            return None
        self.server.offer(base, frame, now_ns)
        return None

    def status(self) -> str:
        return "running" if self.server is not None else "starting"

    def close(self, now_ns: int) -> Outputs:
        if self.server is not None:
            self.server.stop()
        own = self._own_files()
        for path in (self._url_path(), *(own or ())):
            if path is None or not path.exists() or not self.url:
                continue
            try:
                text = path.read_text()
                # The record by pid, the URL files by content: a file another process wrote stays.
                if (json.loads(text).get("pid") == os.getpid()) if path.suffix == ".json" else text.strip() == self.url:
                    path.unlink()
            except (OSError, ValueError, AttributeError):
                pass
        return None
