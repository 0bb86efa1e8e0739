"""Where a running stack keeps its run directory (peer announcements, sockets, specs).

``$PUPPET_RUN_BASE`` holds one directory per running launch, named after the launch. Without
it the base is ``$XDG_RUNTIME_DIR/creature-puppetry`` when ``$XDG_RUNTIME_DIR`` is set (a
per-user directory the system makes private), else ``/tmp/creature-puppetry-<uid>``.
Command-line tools (``puppet topic ...``) find stacks there.

Decision (the ssh-agent and tmux rule): the run base and every run directory must be owned by
this user and writable by nobody else, or nothing runs. Another local user who pre-creates
``/tmp/creature-puppetry-<uid>`` (it is a guessable name in a shared directory) could otherwise
replace sockets with their own publisher or delete peer files (issue 17, item 2). Directories
are created with mode 0700; files written there (:func:`write_private`) with mode 0600.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

#: The environment variable that selects another run base.
RUN_BASE_ENV = "PUPPET_RUN_BASE"


class UnsafeRunDir(RuntimeError):
    """A run base or run directory another user could write to (or that is not a directory)."""


def run_base() -> Path:
    """The directory holding every stack's run directory."""
    env = os.environ.get(RUN_BASE_ENV)
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isabs(xdg) and os.path.isdir(xdg):
        return Path(xdg) / "creature-puppetry"
    return Path(f"/tmp/creature-puppetry-{os.getuid()}")


def run_dir(name: str) -> Path:
    """The run directory of the stack called ``name`` (not created: :func:`prepare_run_dir`)."""
    return run_base() / name


def check_private_dir(path: Path, what: str = "run dir") -> None:
    """Raise :class:`UnsafeRunDir` unless ``path`` is a directory owned by this user that no
    one else can write to (group or world). The message is one line with the fix."""
    uid = os.getuid()
    fix = f"remove it or set {RUN_BASE_ENV}"
    try:
        link = os.lstat(path)
        st = os.stat(path)
    except FileNotFoundError:
        raise UnsafeRunDir(f"{what} {path} does not exist") from None
    if stat.S_ISLNK(link.st_mode) and link.st_uid != uid:
        raise UnsafeRunDir(
            f"{what} {path} is a symlink owned by uid {link.st_uid} (must be a directory owned by uid {uid}): {fix}"
        )
    if not stat.S_ISDIR(st.st_mode):
        raise UnsafeRunDir(f"{what} {path} is not a directory: {fix}")
    mode = stat.S_IMODE(st.st_mode)
    if st.st_uid != uid or mode & 0o022:
        problem = f"owned by uid {st.st_uid}" if st.st_uid != uid else f"mode {mode:04o}"
        raise UnsafeRunDir(f"{what} {path} is {problem} (must be 0700 and owned by uid {uid}): {fix}")


def ensure_private_dir(path: Path, what: str = "run dir") -> Path:
    """Create ``path`` with mode 0700 if missing (parents as usual), then check it is private."""
    try:
        path.mkdir(mode=0o700, parents=True)
    except FileExistsError:
        pass
    check_private_dir(path, what)
    return path


def prepare_run_dir(path: Path) -> Path:
    """Create (0700) and check a run directory, and the run base when it is the parent."""
    path = Path(path)
    base = run_base()
    if path.parent == base:
        ensure_private_dir(base, "run base")
    return ensure_private_dir(path)


def check_run_dir(path: Path) -> None:
    """Check an existing run directory (and the run base when it is the parent) before trusting
    what is in it (peer files, sockets)."""
    path = Path(path)
    if path.parent == run_base():
        check_private_dir(path.parent, "run base")
    check_private_dir(path)


def write_private(path: Path, data: bytes) -> None:
    """Write ``path`` atomically with mode 0600 (temp file made 0600 from the start, then renamed)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # an existing temp file keeps its mode otherwise
        with os.fdopen(fd, "wb", closefd=False) as fh:
            fh.write(data)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def pid_alive(pid: int) -> bool:
    """True if a process with ``pid`` exists (and is not a zombie we can see)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            state = fh.read().rsplit(b")", 1)[1].split()[0]
        return state != b"Z"
    except OSError:
        return True
