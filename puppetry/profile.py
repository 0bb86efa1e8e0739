"""Puppet profiles: the design phase's output, the puppetry phase's input.

One file per creature and designer, holding everything the services need and nothing they
would have to recompute: the DOF set and ranges, the direct mapping (selected feature names and
their evaluator settings, a sparse A and b), the motion classifier as explicit arrays, the
paired cycle clips (the designer's features per frame beside the creature's DOF values) with
their masks, and the rest pose.

File format (versioned, no pickle): a zip archive with

- ``profile.json``: format name and version, scalars, names, nested plain data, and for every
  array its file name, dtype, shape and SHA-256;
- one ``.npy`` file per array (``numpy.load(..., allow_pickle=False)``).

Loading checks the format version, every array's digest (a corrupted or tampered file is
refused), shapes against each other and finiteness; errors name the file and what is wrong.
Sizes are bounded before anything is allocated (the limits below): the header's and every
array's declared size in the zip directory, the actual bytes while reading (a member that
inflates past its declared size is refused), and members or arrays the profile does not use.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from puppetry.rig.dofs import dof_set_id

FORMAT = "creature-puppetry-profile"
PROFILE_VERSION = 1

# -- loader limits (size bombs) ------------------------------------------------------------------
#: Largest ``profile.json`` read (a real one is well under 1 MiB).
MAX_HEADER_BYTES = 16 * 1024 * 1024
#: Largest single ``.npy`` member.
MAX_ARRAY_BYTES = 256 * 1024 * 1024
#: Largest sum of every member's uncompressed size.
MAX_PROFILE_BYTES = 1024 * 1024 * 1024
#: Most members in the archive.
MAX_MEMBERS = 4096
#: Largest magnitude of a DOF limit (radians or metres): beyond it the limits are no limits.
MAX_DOF_LIMIT = 1.0e4

FloatArray = NDArray[np.float64]


class ProfileError(ValueError):
    """A profile file that cannot be used; the message names the file and the problem."""


@dataclass
class CycleProfile:
    """One cyclic motion: what the classifier calls it and what coupling plays."""

    name: str
    mask: FloatArray  # (N,) Eq. 7's m
    human_features: FloatArray  # (M, D) the designer's classifier features per clip frame
    creature_values: FloatArray  # (M, N) the creature clip's DOF values
    fps: float


@dataclass
class Profile:
    """Everything the mapping, classify and blend services need for one creature."""

    creature: str
    designer: str
    dof_names: list[str]
    dof_lower: FloatArray
    dof_upper: FloatArray
    dof_rest: FloatArray
    feature_spec: dict[str, Any]  # CompiledFeatures.spec(): names, fps, window, floor_y
    a_data: FloatArray  # CSR of A (N x K)
    a_indices: NDArray[np.int64]
    a_indptr: NDArray[np.int64]
    b: FloatArray  # (N,)
    classifier: dict[str, Any]  # MotionClassifier.to_arrays(): arrays and plain values
    cycles: list[CycleProfile]
    rest_pose: FloatArray  # (15, 3) the designer's rest pose, stack convention
    fps: float = 30.0
    info: dict[str, Any] = field(default_factory=dict)  # report summary, provenance
    version: int = PROFILE_VERSION

    @property
    def num_dofs(self) -> int:
        return len(self.dof_names)

    @property
    def dof_set(self) -> str:
        """Identifier of the DOF list carried in pose frames (:func:`puppetry.rig.dofs.dof_set_id`)."""
        return dof_set_id(self.creature, self.dof_names)

    def a_dense(self) -> FloatArray:
        """A as a dense (N, K) array."""
        k = len(self.feature_spec.get("names", []))
        a = np.zeros((self.num_dofs, k))
        for i in range(self.num_dofs):
            lo, hi = self.a_indptr[i], self.a_indptr[i + 1]
            a[i, self.a_indices[lo:hi]] = self.a_data[lo:hi]
        return a

    def cycle_names(self) -> list[str]:
        return [c.name for c in self.cycles]

    def validate(self, where: str = "profile") -> None:
        """Check shapes and finiteness; :class:`ProfileError` says what is wrong."""
        n = self.num_dofs
        names = self.feature_spec.get("names", [])
        if not isinstance(names, list):
            raise ProfileError(f"{where}: feature_spec names must be a list, got {type(names).__name__}")
        k = len(names)

        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ProfileError(f"{where}: {msg}")

        need(n > 0, "no DOFs")
        need(len(self.cycles) > 0, "no cycles (the classifier and the blend need at least one cyclic motion)")
        for name in ("dof_lower", "dof_upper", "dof_rest", "b"):
            arr = getattr(self, name)
            need(arr.shape == (n,), f"{name} has shape {arr.shape}, expected ({n},)")
        need(bool(np.all(self.dof_lower <= self.dof_upper)), "a DOF's lower limit exceeds its upper")
        with np.errstate(invalid="ignore"):
            wide = [self.dof_names[i] for i in range(n)
                    if not (abs(self.dof_lower[i]) <= MAX_DOF_LIMIT and abs(self.dof_upper[i]) <= MAX_DOF_LIMIT)]
            need(not wide, f"DOF limits of {', '.join(wide[:5])} lie beyond ±{MAX_DOF_LIMIT:g} "
                 "(MAX_DOF_LIMIT, radians or metres): not limits a puppet can use")
            outside = [f"{self.dof_names[i]} rest {self.dof_rest[i]:g} not in [{self.dof_lower[i]:g}, {self.dof_upper[i]:g}]"
                       for i in range(n) if not self.dof_lower[i] <= self.dof_rest[i] <= self.dof_upper[i]]
        need(not outside, f"the rest pose lies outside the DOF range: {'; '.join(outside[:5])}")
        # Messages and checks never index a shape before its rank is known (a 0-d array from a
        # damaged file must be refused, not raise IndexError).
        need(self.a_indptr.shape == (n + 1,), f"A's row pointers have shape {self.a_indptr.shape}, expected ({n + 1},)")
        need(self.a_data.ndim == 1 and self.a_indices.ndim == 1
             and int(self.a_indptr[-1]) == self.a_data.shape[0] == self.a_indices.shape[0], "A's CSR arrays disagree")
        need(bool(np.all(np.diff(self.a_indptr) >= 0)), "A's row pointers decrease")
        if self.a_indices.size:
            need(int(self.a_indices.min()) >= 0 and int(self.a_indices.max()) < k, "A refers to a feature that is not selected")
        need(self.rest_pose.shape == (15, 3), f"rest_pose has shape {self.rest_pose.shape}, expected (15, 3)")
        for c in self.cycles:
            need(c.mask.shape == (n,), f"cycle {c.name!r}: mask shape {c.mask.shape}, expected ({n},)")
            need(c.creature_values.ndim == 2 and c.creature_values.shape[1] == n, f"cycle {c.name!r}: creature values need {n} columns")
            need(c.human_features.ndim == 2 and c.human_features.shape[0] == c.creature_values.shape[0],
                 f"cycle {c.name!r}: human and creature frame counts differ")
            need(c.fps > 0, f"cycle {c.name!r}: fps must be positive")
        for name, arr in self._arrays().items():
            if np.issubdtype(arr.dtype, np.floating):
                need(bool(np.all(np.isfinite(arr))), f"array {name} holds NaN or Inf")

    # -- file I/O -----------------------------------------------------------------------------

    def _arrays(self) -> dict[str, np.ndarray]:
        arrays: dict[str, np.ndarray] = {
            "dof_lower": self.dof_lower,
            "dof_upper": self.dof_upper,
            "dof_rest": self.dof_rest,
            "a_data": self.a_data,
            "a_indices": self.a_indices,
            "a_indptr": self.a_indptr,
            "b": self.b,
            "rest_pose": self.rest_pose,
        }
        for i, c in enumerate(self.cycles):
            arrays[f"cycle{i}.mask"] = c.mask
            arrays[f"cycle{i}.human_features"] = c.human_features
            arrays[f"cycle{i}.creature_values"] = c.creature_values
        for key, value in self.classifier.items():
            if isinstance(value, np.ndarray):
                arrays[f"classifier.{key}"] = value
        return arrays

    def save(self, path: str | Path) -> Path:
        """Write the profile (validated first)."""
        self.validate()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = self._arrays()
        index: dict[str, Any] = {}
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for name, arr in arrays.items():
                buf = io.BytesIO()
                np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
                data = buf.getvalue()
                fname = f"arrays/{name}.npy"
                zf.writestr(fname, data)
                index[name] = {
                    "file": fname,
                    "dtype": str(arr.dtype),
                    "shape": list(arr.shape),
                    "sha256": hashlib.sha256(data).hexdigest(),
                }
            header = {
                "format": FORMAT,
                "version": self.version,
                "creature": self.creature,
                "designer": self.designer,
                "dof_names": self.dof_names,
                "dof_set": self.dof_set,
                "feature_spec": self.feature_spec,
                "classifier": {k: v for k, v in self.classifier.items() if not isinstance(v, np.ndarray)},
                "classifier_arrays": [k for k, v in self.classifier.items() if isinstance(v, np.ndarray)],
                "cycles": [{"name": c.name, "fps": c.fps} for c in self.cycles],
                "fps": self.fps,
                "info": self.info,
                "arrays": index,
            }
            zf.writestr("profile.json", json.dumps(header, indent=1, sort_keys=True))
        return path


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, limit: int) -> bytes:
    """The member's bytes, never more than ``limit`` + 1 of them (whatever the zip declares)."""
    with zf.open(info) as fh:
        data = fh.read(limit + 1)
    if len(data) > limit:
        raise _TooLarge(len(data))
    return data


class _TooLarge(Exception):
    """Internal: a member inflated past its limit while being read."""


def _limit_error(where: str, what: str, size: int, name: str, limit: int, at_least: bool = False) -> ProfileError:
    return ProfileError(
        f"{where}: {what} is {'over ' if at_least else ''}{size} bytes, over the loader's limit "
        f"{name} = {limit} bytes: not a profile `puppet design fit` writes (corrupt or hostile file)"
    )


def _read_array(zf: zipfile.ZipFile, where: str, name: str, meta: dict[str, Any]) -> np.ndarray:
    if not isinstance(meta, dict) or not isinstance(meta.get("file"), str):
        raise ProfileError(f"{where}: array {name} has no file entry in the header")
    try:
        info = zf.getinfo(meta["file"])
    except KeyError:
        raise ProfileError(f"{where}: array {name} is missing from the file") from None
    if info.file_size > MAX_ARRAY_BYTES:
        raise _limit_error(where, f"array {name}", info.file_size, "MAX_ARRAY_BYTES", MAX_ARRAY_BYTES)
    try:
        data = _read_member(zf, info, min(info.file_size, MAX_ARRAY_BYTES))
    except _TooLarge as exc:
        raise ProfileError(
            f"{where}: array {name} inflates past its declared {info.file_size} bytes "
            f"(read {exc.args[0]}): the file is corrupt"
        ) from None
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError, RuntimeError) as exc:
        # A damaged archive member (bad CRC, bad deflate stream, unsupported or encrypted entry).
        raise ProfileError(f"{where}: array {name} is unreadable, the file is corrupt ({exc})") from None
    if hashlib.sha256(data).hexdigest() != meta.get("sha256"):
        raise ProfileError(
            f"{where}: array {name} does not match its checksum: the file is corrupted or was "
            "modified; re-run `puppet design fit` to make a new profile"
        )
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as exc:
        raise ProfileError(f"{where}: array {name} is not a plain numeric array ({exc})") from None
    if arr.dtype.kind not in "fiu":
        # bool, complex, strings, dates...: np.load reads them without pickle, but no service can
        # use them (a complex A would put complex numbers into every pose).
        raise ProfileError(f"{where}: array {name} is not a plain numeric array (dtype {arr.dtype})")
    if list(arr.shape) != list(meta.get("shape", [])) or str(arr.dtype) != meta.get("dtype"):
        raise ProfileError(f"{where}: array {name} has shape/dtype {arr.shape}/{arr.dtype}, header says {meta.get('shape')}/{meta.get('dtype')}")
    return arr


def load_profile(path: str | Path) -> Profile:
    """Read and validate a profile; :class:`ProfileError` with a clear message otherwise."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise ProfileError(f"{where}: no such profile file (make one with `puppet design fit`)")
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, NotImplementedError, ValueError, EOFError) as exc:
        # NotImplementedError: a damaged central directory can claim an unsupported zip version.
        raise ProfileError(f"{where}: not a profile file ({exc})") from None
    with zf:
        members = zf.infolist()
        if len(members) > MAX_MEMBERS:
            raise _limit_error(where, f"the archive's member count ({len(members)})", len(members), "MAX_MEMBERS", MAX_MEMBERS)
        total = sum(i.file_size for i in members)
        if total > MAX_PROFILE_BYTES:
            raise _limit_error(where, "the archive's uncompressed size", total, "MAX_PROFILE_BYTES", MAX_PROFILE_BYTES)
        try:
            hinfo = zf.getinfo("profile.json")
        except KeyError:
            raise ProfileError(f"{where}: not a profile file (no profile.json inside)") from None
        if hinfo.file_size > MAX_HEADER_BYTES:
            raise _limit_error(where, "profile.json", hinfo.file_size, "MAX_HEADER_BYTES", MAX_HEADER_BYTES)
        try:
            header = json.loads(_read_member(zf, hinfo, min(hinfo.file_size, MAX_HEADER_BYTES)))
        except _TooLarge as exc:
            raise _limit_error(where, "profile.json", exc.args[0], "its declared size", hinfo.file_size, at_least=True) from None
        except (ValueError, zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError, RuntimeError) as exc:
            raise ProfileError(f"{where}: profile header unreadable ({exc})") from None
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise ProfileError(f"{where}: not a creature-puppetry profile")
        version = _check_version(where, header.get("version"))
        try:
            index = header["arrays"]
            if not isinstance(index, dict):
                raise TypeError(f"arrays must be a table, got {type(index).__name__}")
            _check_members(zf, where, header, index)
            arr = {name: _read_array(zf, where, name, meta) for name, meta in index.items()}
            classifier: dict[str, Any] = dict(header["classifier"])
            for key in header["classifier_arrays"]:
                classifier[key] = arr[f"classifier.{key}"]
            cycles = [
                CycleProfile(
                    name=str(c["name"]),
                    fps=float(c["fps"]),
                    mask=arr[f"cycle{i}.mask"],
                    human_features=arr[f"cycle{i}.human_features"],
                    creature_values=arr[f"cycle{i}.creature_values"],
                )
                for i, c in enumerate(header["cycles"])
            ]
            profile = Profile(
                creature=str(header["creature"]),
                designer=str(header["designer"]),
                dof_names=[str(n) for n in header["dof_names"]],
                dof_lower=arr["dof_lower"],
                dof_upper=arr["dof_upper"],
                dof_rest=arr["dof_rest"],
                feature_spec=dict(header["feature_spec"]),
                a_data=arr["a_data"],
                a_indices=arr["a_indices"].astype(np.int64),
                a_indptr=arr["a_indptr"].astype(np.int64),
                b=arr["b"],
                classifier=classifier,
                cycles=cycles,
                rest_pose=arr["rest_pose"],
                fps=float(header.get("fps", 30.0)),
                info=dict(header.get("info", {})),
                version=version,
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:  # e.g. "arrays" not a table
            if isinstance(exc, ProfileError):
                raise
            raise ProfileError(f"{where}: profile is incomplete or malformed ({type(exc).__name__}: {exc})") from None
    if header.get("dof_set") not in (None, profile.dof_set):
        raise ProfileError(f"{where}: DOF names do not match the recorded DOF set id")
    profile.validate(where)
    _check_usable(profile, where)
    return profile


def _check_version(where: str, version: Any) -> int:
    """The header's format version, if this build reads it (generic: :data:`PROFILE_VERSION`)."""
    if isinstance(version, bool) or not isinstance(version, int):
        raise ProfileError(
            f"{where}: profile format version must be an integer, got {type(version).__name__} "
            f"{version!r}: the header is damaged or was not written by `puppet design fit`"
        )
    if version < 1:
        raise ProfileError(f"{where}: profile format version {version} is not a valid version (versions start at 1)")
    if version > PROFILE_VERSION:
        raise ProfileError(
            f"{where}: profile format version {version} is newer than this build reads "
            f"({PROFILE_VERSION}): upgrade creature-puppetry"
        )
    return version


def _check_members(zf: zipfile.ZipFile, where: str, header: dict[str, Any], index: dict[str, Any]) -> None:
    """Refuse arrays the profile does not use and members no array names, before reading any."""
    cycles = header.get("cycles")
    classifier_arrays = header.get("classifier_arrays")
    if not isinstance(cycles, list) or not isinstance(classifier_arrays, list):
        raise TypeError("cycles and classifier_arrays must be lists")
    used = {"dof_lower", "dof_upper", "dof_rest", "a_data", "a_indices", "a_indptr", "b", "rest_pose"}
    for i in range(len(cycles)):
        used |= {f"cycle{i}.mask", f"cycle{i}.human_features", f"cycle{i}.creature_values"}
    used |= {f"classifier.{k}" for k in classifier_arrays}
    unused = sorted(set(index) - used)
    if unused:
        raise ProfileError(
            f"{where}: the header lists {len(unused)} arrays the profile does not use "
            f"({', '.join(unused[:5])}{', ...' if len(unused) > 5 else ''}): refused unread"
        )
    files = {"profile.json"} | {m.get("file") for m in index.values() if isinstance(m, dict)}
    extra = [i.filename for i in zf.infolist() if i.filename not in files and not i.is_dir()]
    if extra:
        raise ProfileError(
            f"{where}: the archive holds {len(extra)} members no array uses "
            f"({', '.join(extra[:5])}{', ...' if len(extra) > 5 else ''}): refused unread"
        )


def _check_usable(profile: Profile, where: str) -> None:
    """Build what the services build (feature evaluator, classifier) once, so a profile whose
    arrays are individually valid but do not fit together is refused here, clearly, instead of
    failing inside a service at start."""
    from puppetry.classify.model import MotionClassifier
    from puppetry.features.pool import compile_from_spec

    try:
        # The classify service turns its queue timing (seconds) into frames with this rate.
        fps = float(profile.fps)
        if not (math.isfinite(fps) and fps > 0.0):
            raise ValueError(f"the profile's fps must be positive, got {profile.fps!r}")
        features = compile_from_spec(profile.feature_spec)
        if features.size != len(profile.feature_spec.get("names", [])):
            raise ValueError("feature spec names do not compile one feature each")
        classifier = MotionClassifier.from_arrays(profile.classifier)
        with np.errstate(all="ignore"):  # an absurd file's overflow is reported below, once
            x = classifier.features.step(profile.rest_pose)
        if not np.all(np.isfinite(x)):
            # e.g. a rest pose 1e308 m out: finite, but nothing the classifier can use
            raise ValueError("the classifier's features of the profile's rest pose hold NaN or Inf")
        decision = int(classifier.svm.predict(x))
        if not -1 <= decision < len(classifier.classes):
            raise ValueError(f"classifier decides {decision} for {len(classifier.classes)} classes")
        tg = classifier.template_gate
        if tg is not None:  # its parts fit (checked when built); one window through each class
            window = classifier.features.recent_body(tg.window)
            for k in np.flatnonzero(tg.gated).tolist():
                if not math.isfinite(tg.distance_one(window, k)):
                    raise ValueError(f"the template gate's distance of class {k} is not finite")
        for c in profile.cycles:
            if c.human_features.shape[1] != x.shape[0]:
                raise ValueError(f"cycle {c.name!r} features have {c.human_features.shape[1]} columns, the classifier {x.shape[0]}")
    except ProfileError:
        raise
    except Exception as exc:  # noqa: BLE001 - any inconsistency is a bad file, said clearly
        raise ProfileError(
            f"{where}: profile parts do not fit together ({type(exc).__name__}: {exc}); "
            "re-run `puppet design fit` to make a new profile"
        ) from None
