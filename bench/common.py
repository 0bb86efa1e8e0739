"""Shared helpers for the benchmarks: percentiles, machine info, result files, tables, stopping a
stack.

Every benchmark writes ``bench/results/<name>.json`` through :func:`write_result`, which adds
the machine it ran on, so a figure is never separated from its context. Figures are
microseconds unless a key says otherwise (``_us``, ``_hz``, ``_fps``, ``_pct``).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import signal
import statistics
import subprocess
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

BENCH_DIR = Path(__file__).resolve().parent
RESULTS_DIR = BENCH_DIR / "results"
REPO_DIR = BENCH_DIR.parent

if str(REPO_DIR) not in sys.path:  # runnable from any cwd even without the editable install
    sys.path.insert(0, str(REPO_DIR))


def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-th percentile (0..100) of ``values`` with linear interpolation; NaN if empty."""
    if not values:
        return math.nan
    s = sorted(values)
    if len(s) == 1:
        return float(s[0])
    k = (len(s) - 1) * q / 100.0
    lo = math.floor(k)
    hi = min(lo + 1, len(s) - 1)
    return float(s[lo] + (s[hi] - s[lo]) * (k - lo))


def summarize(values: Sequence[float], qs: Iterable[float] = (50, 90, 99)) -> dict[str, float]:
    """``{"n", "min", "p50", "p90", "p99", "max", "mean"}`` of ``values`` (rounded to 0.1)."""
    out: dict[str, float] = {"n": float(len(values))}
    if not values:
        return out
    out["min"] = round(float(min(values)), 1)
    for q in qs:
        out[f"p{q:g}"] = round(percentile(values, q), 1)
    out["max"] = round(float(max(values)), 1)
    out["mean"] = round(statistics.fmean(values), 1)
    return out


def median_of(trials: Sequence[Mapping[str, float]], keys: Iterable[str]) -> dict[str, float]:
    """Per key, the median over trials (trials lacking a key are skipped)."""
    out: dict[str, float] = {}
    for k in keys:
        vals = [float(t[k]) for t in trials if k in t and not math.isnan(float(t[k]))]
        if vals:
            out[k] = round(statistics.median(vals), 1)
    return out


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info() -> dict[str, Any]:
    """CPU model, core count, load, Python, pyzmq/libzmq/msgspec versions and the date."""
    info: dict[str, Any] = {
        "cpu_model": _cpu_model(),
        "nproc": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    try:
        info["loadavg_1m"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    try:
        import zmq

        info["pyzmq"] = zmq.__version__
        info["libzmq"] = zmq.zmq_version()
    except ImportError:
        pass
    try:
        import msgspec

        info["msgspec"] = msgspec.__version__
    except ImportError:
        pass
    return info


def cpu_times() -> list[int] | None:
    """The machine's aggregate CPU counters from /proc/stat (jiffies: user, nice, system, idle,
    iowait, irq, softirq, steal), or None where there is no /proc/stat."""
    try:
        with open("/proc/stat") as fh:
            fields = fh.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    values = [int(x) for x in fields[1:9]]
    return values + [0] * (8 - len(values))  # old kernels have fewer counters


def cpu_share(before: list[int] | None, after: list[int] | None) -> dict[str, float]:
    """Over the span between two :func:`cpu_times`: ``busy_pct`` (not idle or iowait) and
    ``steal_pct`` (the hypervisor ran someone else while this VM wanted to run), in % of all
    CPUs' time; NaN without counters. Steal is what a VM's latency tail cannot be tuned out of."""
    if before is None or after is None:
        return {"busy_pct": float("nan"), "steal_pct": float("nan")}
    d = [b - a for a, b in zip(before, after)]
    total = sum(d)
    if total <= 0:
        return {"busy_pct": float("nan"), "steal_pct": float("nan")}
    idle = d[3] + d[4]
    return {"busy_pct": round(100.0 * (total - idle - d[7]) / total, 1), "steal_pct": round(100.0 * d[7] / total, 2)}


def write_result(name: str, result: Mapping[str, Any]) -> Path:
    """Write ``result`` plus machine info to ``bench/results/<name>.json``; returns the path.

    ``result`` should hold a ``"figures"`` mapping ``row -> {column: value}`` (what the tables
    print) and may hold anything else (parameters, raw trial summaries).
    """
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    doc = _strict_json({"name": name, "machine": machine_info(), **result})
    path = RESULTS_DIR / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)
    return path


def _strict_json(v: Any) -> Any:
    """``v`` with every NaN or infinity as None: Python's json writes them as bare ``NaN``,
    which strict parsers (jq, JavaScript's JSON.parse) refuse."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, Mapping):
        return {k: _strict_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_strict_json(x) for x in v]
    return v


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "-"
        if abs(v) >= 1000:
            return f"{v:,.0f}"
        if abs(v) >= 100:
            return f"{v:.0f}"
        if abs(v) >= 10:
            return f"{v:.1f}"
        return f"{v:.2f}"
    return str(v)


def format_table(figures: Mapping[str, Mapping[str, Any]], title: str = "") -> str:
    """A plain-text table: one row per key of ``figures``, columns the union of their keys."""
    cols: list[str] = []
    for row in figures.values():
        for c in row:
            if c not in cols:
                cols.append(c)
    header = ["", *cols]
    rows = [[name, *(_fmt(r.get(c, "")) for c in cols)] for name, r in figures.items()]
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    lines = []
    if title:
        lines.append(title)
    lines.append("  ".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(header, widths))))
    lines.append("  ".join("-" * w for w in widths))
    for r in rows:
        lines.append("  ".join(x.ljust(w) if i == 0 else x.rjust(w) for i, (x, w) in enumerate(zip(r, widths))))
    return "\n".join(lines)


def print_table(figures: Mapping[str, Mapping[str, Any]], title: str = "") -> None:
    """Print :func:`format_table` followed by a blank line."""
    print(format_table(figures, title))
    print()


def short_run_dir(tag: str) -> Path:
    """A fresh run directory under /tmp, short enough for ipc:// socket paths."""
    import tempfile

    d = Path(tempfile.mkdtemp(prefix=f"pb-{tag}-", dir="/tmp"))
    return d


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float, sig: int = signal.SIGINT) -> None:
    """Stop ``proc`` the orderly way (``sig``; SIGINT is the supervisor's Ctrl-C), and kill it
    if it has not exited within ``timeout_s``.

    The orderly stop lets the stack close its services and remove its sockets; the kill is only
    for a bench that hung, so that it never leaves a process behind.
    """
    proc.send_signal(sig)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
