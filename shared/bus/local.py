"""The default one-host bus: a Unix-domain socket in a directory only this user can enter.

`marvel up` without `--listen` routes its mission on `unixsock-stream/<dir>/<mission>.sock`. The kernel checks the
caller's user on every connect (the directory is mode 0700 and the socket is not writable by others), so a process
of another local user cannot join the mission, publish a goal or an e-stop, or declare a liveliness token: no key
or certificate to manage, and nothing listens on a TCP port. The same user's commands from another terminal find
the mission by its id alone (`marvel estop --mission up`, `marvel dashboard --mission up`): when neither
`--connect` nor `--listen` is given, a client connects to this socket.

Why a socket and not the secure profile by default: certificates would also keep other users out, but the user's
own key files would sit in a folder the launcher must create and every command must be told about, and TLS
adds about 12 % to a round trip (p50 438 against 392 µs, `deploy/results/security/`). The socket draws the
same boundary (the user) for nothing; the secure profile (`--security DIR`) is for several hosts, where the
kernel cannot tell users apart.

The directory: `$MARVEL_RUNTIME_DIR` if set, else `$XDG_RUNTIME_DIR/marvel` (the per-user runtime directory of a
login session), else `<tmp>/marvel-<uid>`. It is refused unless it is a real directory (not a link) owned by this
user with no access for others, so another user cannot plant it. Zenoh's listener holds a lock next to the socket:
a second launcher of the same mission on this host is refused, and the socket of a launcher that was killed is
taken over by the next one.
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

from shared.bus.keys import check_id
from shared.errors import SwarmError

SCHEME = "unixsock-stream/"
MAX_SOCKET_PATH = 107
"""Longest path the kernel takes for a Unix-domain socket (sun_path is 108 bytes with its terminating NUL)."""


def runtime_dir(create: bool = True) -> Path:
    """This user's private directory for mission sockets (see the module docstring), made mode 0700 if missing.

    Raises:
        SwarmError: it exists but is not a directory of this user closed to others (named, with why).
    """
    explicit = os.environ.get("MARVEL_RUNTIME_DIR")
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if explicit:
        path = Path(explicit)
    elif xdg and _private(Path(xdg)) is None:
        path = Path(xdg) / "marvel"
    else:
        path = Path(tempfile.gettempdir()) / f"marvel-{os.getuid()}"
    if create:
        try:
            path.mkdir(mode=0o700, parents=bool(explicit), exist_ok=True)
        except OSError as e:
            raise SwarmError(f"cannot make the mission socket directory {path}: {e.strerror}") from None
    why = _private(path)
    if why is not None:
        raise SwarmError(f"{path} {why}: refusing to put a mission's bus there (remove it, or set "
                         "MARVEL_RUNTIME_DIR to a directory of yours with mode 0700)")
    return path


def _private(path: Path) -> str | None:
    """Why `path` is not a private directory of this user (None if it is)."""
    try:
        st = os.lstat(path)
    except OSError as e:
        return f"is unusable ({e.strerror})"
    if stat.S_ISLNK(st.st_mode):
        return "is a symbolic link"
    if not stat.S_ISDIR(st.st_mode):
        return "is not a directory"
    if st.st_uid != os.getuid():
        return f"belongs to uid {st.st_uid}, not to this user ({os.getuid()})"
    if st.st_mode & 0o077:
        return f"is open to other users (mode {stat.S_IMODE(st.st_mode):o}, want 700)"
    return None


def socket_path(mission: str, create: bool = True) -> Path:
    """Where mission `mission`'s one-host bus listens.

    Raises:
        SwarmError: an invalid mission id, an unsafe directory, or a path too long for a socket.
    """
    path = runtime_dir(create) / f"{check_id(mission, 'mission id')}.sock"
    if len(os.fsencode(path)) > MAX_SOCKET_PATH:
        raise SwarmError(f"the mission socket path {path} is longer than {MAX_SOCKET_PATH} bytes: set "
                         "MARVEL_RUNTIME_DIR to a shorter directory")
    return path


def local_endpoint(mission: str, create: bool = True) -> str:
    """The Zenoh endpoint of mission `mission`'s one-host bus (`unixsock-stream/...`)."""
    return SCHEME + str(socket_path(mission, create))


def local_mission_endpoint(mission: str) -> str:
    """The endpoint of a mission running on this host for this user, for operator commands.

    Raises:
        SwarmError: no mission of that id is listening here (its id and where it was looked for are named).
    """
    path = socket_path(mission, create=False)
    if not path.exists():
        raise SwarmError(f"no mission {mission!r} is running on this host for this user (no bus at {path}); "
                         "give its router with --connect ENDPOINT")
    return SCHEME + str(path)


def is_local_socket(endpoint: str) -> bool:
    """Whether `endpoint` is a Unix-domain socket endpoint (reachable from this host only)."""
    return endpoint.strip().startswith(SCHEME)
