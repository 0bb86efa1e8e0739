"""Hardening figures (issue 17): how fast, and in how much memory, each bomb is refused.

Item 5 ("bombs"): every hostile input of the issue is built in a temporary directory, then
opened the way a user would (``puppet info``'s reader with chunk verification, ``puppet
replay``'s message loop, ``load_profile``, ``load_performance``) in a fresh child process that
reports the time to the refusal, the error's first words, and its own peak RSS
(``ru_maxrss``). ``baseline`` is the same child doing the imports only, so the cost of a refusal
is ``peak_rss_mb - baseline``. Before the fix the issue measured: 2 GiB zstd chunk > 120 s at
2.2 GB; 1.5 GB profile.json 3.2 GB; 20 unused 250 MB arrays 5.3 GB and 32 s; a 500 MB CSV line
10 GB; a 1M-row CSV 11 GB.

Writes ``bench/results/hardening.json``: the figures under ``bombs`` (and as rows of
``figures``, for ``run_all``); keys other engineers add for other items are kept.

Usage: ``.venv/bin/python bench/bench_hardening.py [--quick]`` (``--quick``: smaller bombs,
250 MB instead of 2 GiB / 1.5 GB / 500 MB, 4 arrays instead of 20).
"""

from __future__ import annotations

import argparse
import json
import struct
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import IO, Any

from common import REPO_DIR, RESULTS_DIR, print_table, write_result

MiB = 1 << 20
GiB = 1 << 30
OP_CHUNK, OP_FOOTER = 0x06, 0x02
MAGIC = b"\x89MCAP0\r\n"

CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, {repo!r})
kind, path = sys.argv[1], sys.argv[2]
from protocol.recording import RecordingReader, RecordingError
from puppetry.profile import load_profile, ProfileError
from puppetry.importers import load_performance, PerformanceImportError
t0 = time.monotonic()
outcome = "accepted"
try:
    if kind == "baseline":
        pass
    elif kind == "info":
        with RecordingReader(path) as r:
            info = r.info(verify=True)
            outcome = f"damaged: {{info.damaged_chunks}} chunks: {{info.damage[0] if info.damage else ''}}"
    elif kind == "replay":
        with RecordingReader(path) as r:
            n = sum(1 for _ in r.messages())
            outcome = f"{{n}} messages, {{r.damaged_chunks}} damaged chunks skipped"
    elif kind == "profile":
        load_profile(path)
    elif kind == "import":
        load_performance(path)
except (RecordingError, ProfileError, PerformanceImportError) as exc:
    outcome = f"{{type(exc).__name__}}: {{exc}}"
elapsed = time.monotonic() - t0
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({{"time_s": elapsed, "peak_rss_mb": rss, "outcome": outcome}}))
"""


def run_child(kind: str, path: Path, timeout_s: float = 300.0) -> dict[str, Any]:
    code = CHILD.format(repo=str(REPO_DIR))
    try:
        out = subprocess.run(
            [sys.executable, "-c", code, kind, str(path)], capture_output=True, text=True, timeout=timeout_s, check=False
        )
    except subprocess.TimeoutExpired:
        return {"time_s": timeout_s, "peak_rss_mb": float("nan"), "outcome": f"timed out after {timeout_s:.0f} s"}
    if out.returncode != 0 or not out.stdout.strip():
        return {"time_s": float("nan"), "peak_rss_mb": float("nan"), "outcome": f"child failed: {out.stderr.strip()[-300:]}"}
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


# -- the bombs ------------------------------------------------------------------------------------


def _zstd_zeros(n: int) -> bytes:
    import zstandard

    cctx = zstandard.ZstdCompressor(level=3)
    chunks: list[bytes] = []
    with cctx.stream_writer(_Sink(chunks), size=n, closefd=False) as w:
        block = bytes(8 * MiB)
        left = n
        while left:
            k = min(left, len(block))
            w.write(block[:k])
            left -= k
    return b"".join(chunks)


class _Sink:
    def __init__(self, out: list[bytes]) -> None:
        self.out = out

    def write(self, data: bytes) -> int:
        self.out.append(bytes(data))
        return len(data)

    def flush(self) -> None:
        pass


def mcap_bomb(d: Path, size: int, declared: int | None) -> Path:
    """A one-message recording whose only chunk is replaced by ``size`` zeros, zstd-compressed,
    declaring ``declared`` uncompressed bytes (None: the truth)."""
    from protocol.recording import write_frames
    from tests.helpers import skeleton

    src = d / "src.mcap"
    write_frames(src, [("capture.skeleton", skeleton(0, 1))])
    data = src.read_bytes()
    pos = 8
    while True:
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == OP_CHUNK:
            break
        pos += 9 + length
    payload = _zstd_zeros(size)
    body = (
        struct.pack("<QQQI", 1, 1, size if declared is None else declared, 0)
        + struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", len(payload)) + payload
    )
    name = "mcap-true.mcap" if declared is None else "mcap-lying.mcap"
    out = d / name
    footer = struct.pack("<BQQQI", OP_FOOTER, 20, 0, 0, 0)
    out.write_bytes(data[:pos] + struct.pack("<BQ", OP_CHUNK, len(body)) + body + footer + MAGIC)
    return out


FIXTURE = REPO_DIR / "tests" / "data" / "puppetry" / "mammoth.puppet"


def _copy_profile(dst: Path) -> tuple[zipfile.ZipFile, dict[str, Any]]:
    with zipfile.ZipFile(FIXTURE) as src:
        header = json.loads(src.read("profile.json"))
        members = {i.filename: src.read(i) for i in src.infolist() if i.filename != "profile.json"}
    zf = zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True)
    for name, data in members.items():
        zf.writestr(name, data)
    return zf, header


def _write_fill(w: IO[bytes], size: int, fill: bytes) -> None:
    """Write ``size`` bytes of ``fill`` repeated to ``w``, about a MiB at a time (a bomb is never
    held in memory whole)."""
    block = fill * (MiB // len(fill))
    left = size
    while left:
        k = min(left, len(block))
        w.write(block[:k])
        left -= k


def _stream_member(zf: zipfile.ZipFile, name: str, size: int, fill: bytes) -> None:
    with zf.open(name, "w", force_zip64=True) as w:
        _write_fill(w, size, fill)


def profile_big_json(d: Path, size: int) -> Path:
    out = d / "big-json.puppet"
    zf, header = _copy_profile(out)
    text = json.dumps(header).encode()
    with zf.open("profile.json", "w", force_zip64=True) as w:
        w.write(text[:-1] + b',"pad": "')
        _write_fill(w, size, b"x")
        w.write(b'"}')
    zf.close()
    return out


def profile_unused_arrays(d: Path, count: int, size: int) -> Path:
    out = d / "unused-arrays.puppet"
    zf, header = _copy_profile(out)
    for i in range(count):
        name = f"arrays/junk{i}.npy"
        header["arrays"][f"junk{i}"] = {"file": name, "dtype": "float64", "shape": [size // 8], "sha256": "0"}
        _stream_member(zf, name, size, b"\0")
    zf.writestr("profile.json", json.dumps(header))
    zf.close()
    return out


def csv_long_line(d: Path, size: int) -> Path:
    out = d / "long-line.csv"
    with out.open("wb") as fh:
        fh.write(b"t,head_x,head_y,head_z\n0,")
        _write_fill(fh, size, b"1")
        fh.write(b",1,2\n")
    return out


def csv_many_rows(d: Path, rows: int) -> Path:
    from puppetry.human import JOINTS

    out = d / "many-rows.csv"
    header = "t," + ",".join(f"{j}_{a}" for j in JOINTS for a in "xyz") + "\n"
    cells = ",".join(["0.125", "1.25", "2.5"] * len(JOINTS))
    with out.open("w") as fh:
        fh.write(header)
        batch = 10_000
        for start in range(0, rows, batch):
            fh.write("".join(f"{(start + i) / 30:.6f},{cells}\n" for i in range(min(batch, rows - start))))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    big = 256 * MiB if args.quick else 2 * GiB
    json_size = 256 * MiB if args.quick else 1536 * MiB
    arrays = (4, 250 * MiB) if args.quick else (20, 250 * MiB)
    line = 64 * MiB if args.quick else 500 * MiB
    rows = 1_000_000
    bombs: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-hardening-") as tmp:
        d = Path(tmp)
        bombs["baseline (imports only)"] = run_child("baseline", d)
        cases = [
            (f"mcap: one {big // MiB} MiB zstd chunk (info)", "info", lambda: mcap_bomb(d, big, None)),
            (f"mcap: one {big // MiB} MiB zstd chunk (replay)", "replay", lambda: d / "mcap-true.mcap"),
            (f"mcap: chunk declaring 1 KiB, holding {big // MiB} MiB (info)", "info", lambda: mcap_bomb(d, big, 1024)),
            (f"profile: {json_size // MiB} MiB profile.json", "profile", lambda: profile_big_json(d, json_size)),
            (f"profile: {arrays[0]} unused {arrays[1] // MiB} MiB arrays", "profile", lambda: profile_unused_arrays(d, *arrays)),
            (f"csv: one {line // MiB} MiB line", "import", lambda: csv_long_line(d, line)),
            (f"csv: {rows} rows", "import", lambda: csv_many_rows(d, rows)),
        ]
        for label, kind, build in cases:
            path = build()
            r = run_child(kind, path)
            r["file_bytes"] = path.stat().st_size
            r["time_s"] = round(float(r["time_s"]), 3)
            r["peak_rss_mb"] = round(float(r["peak_rss_mb"]), 1)
            r["outcome"] = str(r["outcome"])[:200]
            bombs[label] = r
            print(f"{label}: {r['time_s']} s, {r['peak_rss_mb']} MB peak RSS: {r['outcome'][:100]}", flush=True)
    for r in bombs.values():
        r["time_s"] = round(float(r["time_s"]), 3)
        r["peak_rss_mb"] = round(float(r["peak_rss_mb"]), 1)
    base = bombs["baseline (imports only)"]["peak_rss_mb"]
    for r in bombs.values():
        r["rss_over_baseline_mb"] = round(float(r["peak_rss_mb"]) - float(base), 1)
    figures = {f"bomb: {k}": {"time_s": v["time_s"], "peak_rss_mb": v["peak_rss_mb"]} for k, v in bombs.items()}
    existing: dict[str, Any] = {}
    path = RESULTS_DIR / "hardening.json"
    if path.exists():
        try:
            existing = json.loads(path.read_text())
        except (OSError, ValueError):
            existing = {}
    keep = {k: v for k, v in existing.items() if k not in ("name", "machine", "bombs", "figures")}
    old_figures = {k: v for k, v in (existing.get("figures") or {}).items() if not str(k).startswith("bomb: ")}
    write_result(
        "hardening",
        {
            **keep,
            "title": existing.get("title", "issue 17 hardening"),
            "figures": {**old_figures, **figures},
            "bombs": {"quick": args.quick, "results": bombs},
        },
    )
    print_table(figures, "bombs: time to refuse and peak RSS of the refusing process")
    return 0


if __name__ == "__main__":
    sys.exit(main())
