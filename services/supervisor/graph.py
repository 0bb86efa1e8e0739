"""``puppet launch FILE --graph``: a launch file's dataflow, from the code that runs it.

Who publishes which topic, who subscribes to it, and where each process runs, derived from the
same validated :class:`~services.supervisor.launch.LaunchFile` and the same rule the supervisor
uses to tell a publisher which subscribers to wait for (:func:`topic_subscribers` in
:mod:`services.supervisor.supervisor`: a service subscribes to a topic when its declared inputs
contain it), so the drawing cannot drift from what runs (as ``dora graph`` draws a dataflow from
the file that runs it). Three renderings: plain text (the default), Graphviz DOT and Mermaid.

- **Topics**: each declared output, its publisher and its subscribers in this file. Every
  service also publishes ``sys.heartbeat`` (the supervisor subscribes) and ``sys.log``: one line
  each, not one per service.
- **Inputs from outside the file**: a declared input that no service here publishes (the
  e-stop tool's ``sys.estop``; another machine's topics through ``static_peers``/``connect``).
- **Machines**: one launch file is one machine's supervisor. Each service's publisher endpoint
  (``ipc`` in the run directory, or ``tcp://HOST:PORT``; a non-loopback host is reachable from
  other machines), and every static or per-service peer endpoint (a publisher on another
  machine) with the services that subscribe to it.

Pure: reads the launch file object only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from services.runtime.bus import is_loopback_host
from services.supervisor.launch import LaunchFile
from services.supervisor.supervisor import topic_subscribers

#: Topics the runner publishes for every service (not in any declaration).
RUNNER_TOPICS = ("sys.heartbeat", "sys.log")
#: What the supervisor itself subscribes to.
SUPERVISOR = "supervisor"

FORMATS = ("text", "dot", "mermaid")


@dataclass
class Dataflow:
    """The wiring of one launch file (see the module docstring)."""

    name: str
    path: str
    services: list[tuple[str, str]]  # (name, type) of the enabled services, in start order
    after: dict[str, tuple[str, ...]]  # service -> the services it starts after
    #: (publisher, topic, subscribers) per declared output, in start order.
    topics: list[tuple[str, str, list[str]]] = field(default_factory=list)
    #: Runner topics (every service publishes them) -> subscribers.
    runner: dict[str, list[str]] = field(default_factory=dict)
    #: Declared inputs no service of this file publishes: topic -> subscribers.
    external: dict[str, list[str]] = field(default_factory=dict)
    #: service -> its publisher endpoint, and whether other machines can reach it.
    binds: dict[str, tuple[str, bool]] = field(default_factory=dict)
    #: Publisher endpoints on other machines -> the services that subscribe to them.
    remote: dict[str, list[str]] = field(default_factory=dict)
    disabled: list[str] = field(default_factory=list)


def dataflow(launch: LaunchFile) -> Dataflow:
    """The dataflow of ``launch`` (enabled services only; disabled ones are listed)."""
    enabled = launch.enabled()
    df = Dataflow(
        name=launch.name,
        path=str(launch.path),
        services=[(s.name, s.type) for s in enabled],
        after={s.name: s.after for s in enabled},
        disabled=[n for n, s in launch.services.items() if not s.enabled],
    )
    published: set[str] = set()
    heartbeat: set[str] = set()
    for svc in enabled:
        for topic, subs in topic_subscribers(launch, svc.name).items():
            if topic == "sys.heartbeat":
                heartbeat.update(subs)
                continue
            df.topics.append((svc.name, topic, subs))
            published.add(topic)
    # Topics in dataflow order (a publisher after the publishers it subscribes to), then start order.
    depth = {s.name: 0 for s in enabled}
    producers = {topic: pub for pub, topic, _ in df.topics}
    for _ in enabled:  # longest path from a source; bounded, so a cycle cannot loop forever
        for svc in enabled:
            ups = [depth[producers[t]] + 1 for t in svc.declaration.inputs if producers.get(t, svc.name) != svc.name]
            depth[svc.name] = min(len(enabled), max([0, *ups]))
    order = {s.name: i for i, s in enumerate(enabled)}
    df.topics.sort(key=lambda e: (depth[e[0]], order[e[0]]))
    df.runner["sys.heartbeat"] = [SUPERVISOR, *(s.name for s in enabled if s.name in heartbeat)]
    df.runner["sys.log"] = [s.name for s in enabled if "sys.log" in s.declaration.inputs]
    for svc in enabled:
        for topic in svc.declaration.inputs:
            if topic not in published and topic not in RUNNER_TOPICS:
                df.external.setdefault(topic, []).append(svc.name)
        transport, host, port = launch.bind_of(svc.name)
        if transport == "ipc":
            df.binds[svc.name] = (f"ipc://<run dir>/{svc.name}.sock", False)
        else:
            df.binds[svc.name] = (f"tcp://{host}:{port or '<any free port>'}", not is_loopback_host(host))
        for ep in launch.peers_of(svc.name):
            df.remote.setdefault(ep, []).append(svc.name)
    return df


def _join(names: list[str]) -> str:
    return ", ".join(names) if names else "(no subscriber in this file)"


def render_text(df: Dataflow) -> str:
    """The dataflow as plain text."""
    width = max([len(n) for n, _ in df.services] + [len("every service")])
    twidth = max([len(t) for _, t, _ in df.topics] + [len(t) for t in (*df.runner, *df.external)] + [5])
    lines = [f"{df.name} ({df.path}): {len(df.services)} services, started in this order: "
             + ", ".join(n + (f" (after {', '.join(df.after[n])})" if df.after[n] else "") for n, _ in df.services)]
    if df.disabled:
        lines.append(f"disabled: {', '.join(df.disabled)}")
    lines += ["", "topics (publisher  topic  -> subscribers):"]
    for pub, topic, subs in df.topics:
        lines.append(f"  {pub:<{width}}  {topic:<{twidth}}  -> {_join(subs)}")
    for topic, subs in df.runner.items():
        lines.append(f"  {'every service':<{width}}  {topic:<{twidth}}  -> {_join(subs)}")
    if df.external:
        lines += ["", "inputs no service of this file publishes (tools, other machines):"]
        for topic, subs in df.external.items():
            lines.append(f"  {'(outside)':<{width}}  {topic:<{twidth}}  -> {_join(subs)}")
    lines += ["", "machines:", f"  this machine (one supervisor for {df.name}):"]
    for n, typ in df.services:
        ep, exposed = df.binds[n]
        lines.append(f"    {n:<{width}}  {typ:<10} publishes on {ep}" + ("  (reachable from other machines)" if exposed else ""))
    for ep, subs in df.remote.items():
        lines.append(f"  another machine's publisher {ep}  -> {', '.join(subs)}")
    if not df.remote:
        lines.append("  no other machine (no static_peers or connect endpoints)")
    return "\n".join(lines) + "\n"


def _q(text: str) -> str:
    """A double-quoted DOT string (a newline becomes DOT's ``\\n``)."""
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def _drawn_services(df: Dataflow) -> list[tuple[str, str, str | None]]:
    """(name, type, endpoint) of each service as the drawings show it: the endpoint only where
    other machines can reach it (an ipc or loopback one says nothing about the wiring)."""
    drawn: list[tuple[str, str, str | None]] = []
    for n, typ in df.services:
        ep, exposed = df.binds[n]
        drawn.append((n, typ, ep if exposed else None))
    return drawn


def _topic_edges(df: Dataflow) -> list[tuple[str, str, str]]:
    """(publisher, topic, subscriber) of the drawings' arrows: one per subscriber of each output."""
    return [(pub, topic, s) for pub, topic, subs in df.topics for s in subs]


def render_dot(df: Dataflow) -> str:
    """The dataflow as a Graphviz DOT digraph (data topics and outside inputs; heartbeats and
    logs, which every service sends, are left out of the drawing)."""
    out = [f"digraph {_q(df.name)} {{", "  rankdir=LR;", "  node [shape=box, style=rounded];",
           f"  subgraph cluster_local {{ label={_q('this machine: ' + df.name)};"]
    for n, typ, ep in _drawn_services(df):
        label = f"{n}\n({typ})" + ("\n" + ep if ep else "")
        out.append(f"    {_q(n)} [label={_q(label)}];")
    out.append("  }")
    for pub, topic, s in _topic_edges(df):
        out.append(f"  {_q(pub)} -> {_q(s)} [label={_q(topic)}];")
    for i, (topic, subs) in enumerate(df.external.items()):
        src = f"outside_{i}"
        out.append(f"  {src} [label={_q('outside: ' + topic)}, shape=plaintext];")
        for s in subs:
            out.append(f"  {src} -> {_q(s)} [label={_q(topic)}, style=dashed];")
    for i, (ep, subs) in enumerate(df.remote.items()):
        src = f"remote_{i}"
        out.append(f"  {src} [label={_q('another machine: ' + ep)}, shape=box3d];")
        for s in subs:
            out.append(f"  {src} -> {_q(s)} [style=dashed];")
    out.append("}")
    return "\n".join(out) + "\n"


def render_mermaid(df: Dataflow) -> str:
    """The dataflow as a Mermaid flowchart (as :func:`render_dot`)."""
    ids = {n: f"s{i}" for i, (n, _) in enumerate(df.services)}

    def label(text: str) -> str:
        return '"' + text.replace('"', "#quot;") + '"'

    out = ["flowchart LR", f"  subgraph local[{label('this machine: ' + df.name)}]"]
    for n, typ, ep in _drawn_services(df):
        out.append(f"    {ids[n]}[{label(f'{n}<br>({typ})' + ('<br>' + ep if ep else ''))}]")
    out.append("  end")
    for pub, topic, s in _topic_edges(df):
        out.append(f"  {ids[pub]} -- {label(topic)} --> {ids[s]}")
    for i, (topic, subs) in enumerate(df.external.items()):
        out.append(f"  x{i}([{label('outside: ' + topic)}])")
        for s in subs:
            out.append(f"  x{i} -. {label(topic)} .-> {ids[s]}")
    for i, (ep, subs) in enumerate(df.remote.items()):
        out.append(f"  r{i}[({label('another machine: ' + ep)})]")
        for s in subs:
            out.append(f"  r{i} -.-> {ids[s]}")
    return "\n".join(out) + "\n"


def render(launch: LaunchFile, fmt: str = "text") -> str:
    """``launch``'s dataflow as ``fmt`` (one of :data:`FORMATS`)."""
    df = dataflow(launch)
    if fmt == "dot":
        return render_dot(df)
    if fmt == "mermaid":
        return render_mermaid(df)
    if fmt != "text":
        raise ValueError(f"graph format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    return render_text(df)
