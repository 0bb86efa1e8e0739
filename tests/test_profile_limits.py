"""Profile files that are bombs or hold nonsense (issue 17 items 5 and 8)."""

from __future__ import annotations

import hashlib
import io
import json
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from puppetry import profile as prof_mod
from puppetry.profile import PROFILE_VERSION, ProfileError, load_profile

FIXTURE = Path(__file__).resolve().parent / "data" / "puppetry" / "mammoth.puppet"


def rewrite(
    dst: Path,
    header_edit: Callable[[dict[str, Any]], None] | None = None,
    arrays: dict[str, np.ndarray] | None = None,
    extra: dict[str, bytes] | None = None,
    raw_header: bytes | None = None,
) -> Path:
    """The fixture profile with its header edited, arrays replaced and members added."""
    with zipfile.ZipFile(FIXTURE) as src:
        header = json.loads(src.read("profile.json"))
        members = {i.filename: src.read(i) for i in src.infolist() if i.filename != "profile.json"}
    for name, arr in (arrays or {}).items():
        buf = io.BytesIO()
        np.save(buf, arr, allow_pickle=False)
        data = buf.getvalue()
        fname = header["arrays"][name]["file"]
        members[fname] = data
        header["arrays"][name].update(shape=list(arr.shape), dtype=str(arr.dtype), sha256=hashlib.sha256(data).hexdigest())
    if header_edit:
        header_edit(header)
    members.update(extra or {})
    with zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
        zf.writestr("profile.json", raw_header if raw_header is not None else json.dumps(header).encode())
    return dst


def test_the_fixture_loads(tmp_path: Path) -> None:
    load_profile(rewrite(tmp_path / "same.puppet"))


def test_an_oversized_profile_json_is_refused_before_reading(tmp_path: Path) -> None:
    pad = b" " * (prof_mod.MAX_HEADER_BYTES + 1)
    bad = rewrite(tmp_path / "big.puppet", raw_header=b'{"format": "creature-puppetry-profile"' + pad + b"}")
    assert bad.stat().st_size < FIXTURE.stat().st_size + 1_000_000  # small: the bomb is the inflated size
    t0 = time.monotonic()
    with pytest.raises(ProfileError, match="MAX_HEADER_BYTES"):
        load_profile(bad)
    assert time.monotonic() - t0 < 1.0


def test_unused_arrays_are_refused_unread(tmp_path: Path) -> None:
    big = bytes(50_000_000)  # deflates to ~50 KB each

    def add(h: dict[str, Any]) -> None:
        for i in range(5):
            h["arrays"][f"junk{i}"] = {"file": f"arrays/junk{i}.npy", "dtype": "float64", "shape": [1], "sha256": "0"}

    bad = rewrite(tmp_path / "junk.puppet", add, extra={f"arrays/junk{i}.npy": big for i in range(5)})
    t0 = time.monotonic()
    with pytest.raises(ProfileError, match="does not use"):
        load_profile(bad)
    assert time.monotonic() - t0 < 1.0
    stray = rewrite(tmp_path / "stray.puppet", extra={"arrays/stray.npy": b"x"})
    with pytest.raises(ProfileError, match="no array uses"):
        load_profile(stray)


def test_a_huge_total_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(prof_mod, "MAX_PROFILE_BYTES", 1_000_000)
    with pytest.raises(ProfileError, match="MAX_PROFILE_BYTES"):
        load_profile(rewrite(tmp_path / "p.puppet"))


@pytest.mark.parametrize(
    ("version", "message"),
    [
        (0, "version 0 is not a valid version"),
        (-1, "version -1 is not a valid version"),
        ("1", "must be an integer, got str '1'"),
        (True, "must be an integer, got bool"),
        (PROFILE_VERSION + 1, f"version {PROFILE_VERSION + 1} is newer than this build reads \\({PROFILE_VERSION}\\)"),
    ],
)
def test_bad_versions_are_named_correctly(tmp_path: Path, version: Any, message: str) -> None:
    def edit(h: dict[str, Any]) -> None:
        h["version"] = version

    with pytest.raises(ProfileError, match=message):
        load_profile(rewrite(tmp_path / "v.puppet", edit))


def test_a_profile_without_cycles_is_refused(tmp_path: Path) -> None:
    def edit(h: dict[str, Any]) -> None:
        h["cycles"] = []
        for k in [k for k in h["arrays"] if k.startswith("cycle")]:
            del h["arrays"][k]

    with zipfile.ZipFile(FIXTURE) as z:
        keep = [i.filename for i in z.infolist()]
    bad = tmp_path / "nocycles.puppet"
    rewrite(bad, edit)
    # drop the cycle members too, so only the "no cycles" check can refuse it
    with zipfile.ZipFile(bad) as z:
        members = {n: z.read(n) for n in z.namelist() if not n.startswith("arrays/cycle")}
    with zipfile.ZipFile(bad, "w") as z:
        for n, d in members.items():
            z.writestr(n, d)
    assert len(members) < len(keep)
    with pytest.raises(ProfileError, match="no cycles"):
        load_profile(bad)


def test_absurd_dof_limits_and_a_rest_outside_them_are_refused(tmp_path: Path) -> None:
    p = load_profile(FIXTURE)
    n = p.num_dofs
    lower = p.dof_lower.copy()
    lower[0] = -1e300
    upper = p.dof_upper.copy()
    upper[0] = 1e300
    with pytest.raises(ProfileError, match="MAX_DOF_LIMIT"):
        load_profile(rewrite(tmp_path / "wide.puppet", arrays={"dof_lower": lower, "dof_upper": upper}))
    rest = p.dof_upper + 0.5
    with pytest.raises(ProfileError, match="rest pose lies outside the DOF range"):
        load_profile(rewrite(tmp_path / "rest.puppet", arrays={"dof_rest": rest}))
    assert n > 0
