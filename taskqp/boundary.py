"""The process boundary every taskqp command shares: one-line errors, signals, stdout, outputs.

Used by ``taskqp run``/``robots`` (:mod:`taskqp.cli.main`), ``design``
(:mod:`taskqp.design.command`), ``compare`` and ``bench`` (:mod:`taskqp.eval`);
a core module (it imports only :mod:`taskqp.errors`), so every layer with a
command can use it:

* :func:`guarded`: a :class:`~taskqp.errors.TaskqpError` is one line on stderr
  and exit code 2; Ctrl-C is one line ("interrupted") and exit code 130;
  SIGTERM is turned into a :class:`Terminated` exception (so ``finally``
  blocks stop servers and worker pools) and exit code 143. No traceback.
* :class:`StdoutToStderr`: with ``--json`` stdout carries the JSON object
  alone — file descriptor 1 (C libraries' ``printf`` too, e.g. OSQP's
  "Polishing not needed") and ``sys.stdout`` (a ``print`` in a task file)
  go to stderr for the whole run, and are restored to print the JSON.
* :func:`check_output_file`, :func:`check_zmq_url`, :func:`check_file_name`,
  :func:`check_number`: argument checks made before anything runs.
* :class:`OutputDir`: an ``--out`` folder, checked writable up front. A
  non-empty folder that holds no previous output of the same command is
  refused unless ``force``; the previous outputs of that command (listed in
  its manifest ``.taskqp-COMMAND.json``, or recognised from their content)
  are removed just before the new ones are written; other files are kept.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import math
import os
import re
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

from taskqp.errors import InputError, TaskqpError

#: Exit code of a taskqp error (bad input, unreadable file, ...).
EXIT_ERROR = 2
#: Exit code after Ctrl-C (128 + SIGINT, as shells report it).
EXIT_INTERRUPTED = 130
#: Exit code when stdout's reader closed the pipe (128 + SIGPIPE, as shells report it).
EXIT_BROKEN_PIPE = 141


class Terminated(BaseException):
    """SIGTERM arrived (raised in the main thread by :func:`guarded`'s handler)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def one_line(text: object) -> str:
    """``text`` on one line (newlines folded)."""
    return " ".join(str(text).split())


def error(text: object) -> None:
    """``taskqp: error: TEXT`` on stderr."""
    print(f"taskqp: error: {one_line(text)}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    """In the main thread: SIGTERM raises :class:`Terminated` (once; a second
    SIGTERM during the cleanup gets the default action)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: FrameType | None) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        raise Terminated(signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def guarded(body: Callable[[], int]) -> int:
    """``body()``'s exit code; a taskqp error, Ctrl-C or SIGTERM as one line on stderr."""
    try:
        with _sigterm_raises():
            return body()
    except TaskqpError as exc:
        error(exc)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("taskqp: interrupted", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    except Terminated as exc:
        print("taskqp: terminated (SIGTERM)", file=sys.stderr, flush=True)
        return 128 + exc.signum
    except BrokenPipeError:  # the reader went away (`taskqp robots | head`): stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes at exit
        return EXIT_BROKEN_PIPE


# ------------------------------------------------------------------ --json
def _flush_c_stdio() -> None:
    """fflush(NULL): C libraries' buffered stdout reaches its descriptor now."""
    with contextlib.suppress(OSError, AttributeError, TypeError):
        ctypes.CDLL(None).fflush(None)


class StdoutToStderr:
    """While active, everything written to stdout — by Python or by C code —
    goes to stderr (``enabled=False``: does nothing). Print the JSON after it."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self._fd: int | None = None
        self._stdout: Any = None

    def __enter__(self) -> StdoutToStderr:
        if not self.enabled:
            return self
        with contextlib.suppress(OSError, ValueError, AttributeError):  # closed or None
            sys.stdout.flush()
        _flush_c_stdio()
        try:
            self._fd = os.dup(1)
            os.dup2(2, 1)
        except OSError:  # no descriptor 1 or 2: Python's stream alone
            self._fd = None
        self._stdout, sys.stdout = sys.stdout, sys.stderr
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if not self.enabled:
            return
        try:
            with contextlib.suppress(OSError, ValueError, AttributeError):
                sys.stdout.flush()
            _flush_c_stdio()
        finally:
            if self._fd is not None:
                os.dup2(self._fd, 1)
                os.close(self._fd)
                self._fd = None
            sys.stdout = self._stdout


# ----------------------------------------------------------- argument checks
def check_number(option: str, value: float | int | None, *, low: float | None = None,
                 high: float | None = None, strict_low: bool = False) -> None:
    """InputError unless ``value`` (None passes) is finite and within [low, high]
    (``strict_low``: > low)."""
    if value is None:
        return
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if strict_low else value >= low
    if ok and high is not None:
        ok = value <= high
    if not ok:
        if low is not None and high is not None:
            want = f"from {low:g} to {high:g}"
        elif low is not None:
            want = f"{'>' if strict_low else '>='} {low:g}"
        else:
            want = f"<= {high:g}"
        raise InputError(f"{option}: expected a finite number {want}, got {value!r}")


def check_file_name(option: str, name: str) -> str:
    """``name`` as a plain file name (no folder part): InputError otherwise."""
    seps = {"/", "\\", os.sep, *(os.altsep or "")}
    if (not name or name in (".", "..") or any(c in name for c in seps) or "\0" in name
            or len(name) > 200 or name != name.strip()):
        raise InputError(f"{option}: {name!r} is not a plain file name (no folders, no "
                         "'..', no separators; the file is written inside --out)")
    return name


def check_output_file(option: str, path: str | os.PathLike[str]) -> Path:
    """``path`` as a file that can be written: not a folder, its folder exists and
    accepts a new file (tried, then removed). InputError otherwise."""
    p = Path(path)
    if str(path) == "" or p.is_dir():
        raise InputError(f"{option}: {str(path)!r} is a folder, not a file name")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{option}: the folder {str(parent)!r} does not exist")
    existed = p.exists()
    try:
        with open(p, "ab"):
            pass
    except OSError as exc:
        raise InputError(f"{option}: cannot write {str(p)!r} ({exc.strerror or exc})") from None
    if not existed:
        with contextlib.suppress(OSError):
            p.unlink()
    return p


_ZMQ_URL = re.compile(r"^(tcp://(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.*-]+):[0-9]{1,5}|ipc://\S+)$")


def check_zmq_url(option: str, url: str) -> str:
    """``url`` as a ZeroMQ endpoint ``tcp://HOST:PORT`` (or ``ipc://PATH``)."""
    m = _ZMQ_URL.match(url)
    port_ok = url.startswith("ipc://") or (m is not None and
                                           0 < int(url.rsplit(":", 1)[1]) < 65536)
    if m is None or not port_ok:
        raise InputError(f"{option}: {url!r} is not a ZeroMQ address such as "
                         "tcp://127.0.0.1:6000 (the zmq_url a meshcat server prints)")
    return url


# ------------------------------------------------------------------- --out
def _inside(root: Path, rel: str) -> Path | None:
    """``root/rel`` when ``rel`` is a relative path that stays inside ``root``."""
    if not isinstance(rel, str) or not rel or os.path.isabs(rel):
        return None
    norm = os.path.normpath(rel)
    if norm.startswith("..") or norm == ".":
        return None
    return root / norm


class OutputDir:
    """An ``--out`` folder of the command ``command`` (module docstring).

    ``recognise(folder)`` returns the files (relative paths) of a previous
    output of this command that carries no manifest (written before there were
    manifests), or None. ``forced`` are the names removed with ``force`` from a
    folder that holds no recognisable previous output (the command's fixed
    output names: they would be overwritten anyway).
    """

    def __init__(self, out: str | os.PathLike[str], command: str, *, force: bool = False,
                 recognise: Callable[[Path], list[str] | None] | None = None,
                 forced: Iterable[str] = (), option: str = "--out") -> None:
        self.path = Path(out)
        self.command = command
        self.option = option
        self.manifest = self.path / f".taskqp-{command}.json"
        if self.path.exists() and not self.path.is_dir():
            raise InputError(f"{option}: {str(out)!r} exists and is not a folder")
        previous = self._read_manifest()
        if previous is None and self.path.is_dir() and recognise is not None:
            previous = recognise(self.path)
        try:
            entries = list(self.path.iterdir()) if self.path.is_dir() else []
        except OSError as exc:
            raise InputError(f"{option}: cannot list {str(out)!r} "
                             f"({exc.strerror or exc})") from None
        if entries and previous is None:
            if not force:
                raise InputError(
                    f"{option}: {str(out)!r} is not empty and holds no previous `taskqp "
                    f"{command}` output; refusing to overwrite it. Choose a new or empty "
                    f"folder, or pass --force (the files `taskqp {command}` writes are "
                    "replaced, other files are kept)")
            previous = list(forced)
        self.previous = list(previous or [])
        self._check_writable()

    def _read_manifest(self) -> list[str] | None:
        try:
            data = json.loads(self.manifest.read_text())
        except (OSError, ValueError):
            return None
        files = data.get("files") if isinstance(data, dict) else None
        if data.get("command") != f"taskqp {self.command}" or not isinstance(files, list):
            return None
        return [f for f in files if isinstance(f, str)]

    def _check_writable(self) -> None:
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            fd, probe = tempfile.mkstemp(prefix=".taskqp-probe-", dir=self.path)
            os.close(fd)
            os.unlink(probe)
        except OSError as exc:
            raise InputError(f"{self.option}: cannot write to {str(self.path)!r} "
                             f"({exc.strerror or exc})") from None

    def clear(self) -> None:
        """Remove the previous outputs of this command (files only, inside the
        folder; sub-folders left empty by that are removed too)."""
        folders: set[Path] = set()
        for rel in self.previous:
            target = _inside(self.path, rel)
            if target is None:
                continue
            if target.is_file() or target.is_symlink():
                with contextlib.suppress(OSError):
                    target.unlink()
                folders.update(p for p in target.parents if p != self.path
                               and self.path in p.parents)
        for folder in sorted(folders, key=lambda p: len(p.parts), reverse=True):
            with contextlib.suppress(OSError):
                folder.rmdir()  # only when empty
        with contextlib.suppress(OSError):
            self.manifest.unlink()

    def commit(self, files: Iterable[str | os.PathLike[str]]) -> None:
        """Write the manifest listing ``files`` (paths inside the folder)."""
        root = os.path.abspath(self.path)
        rel = []
        for f in files:
            r = os.path.relpath(os.path.abspath(f), root)
            if _inside(self.path, r) is not None:
                rel.append(Path(r).as_posix())
        self.manifest.write_text(json.dumps({
            "command": f"taskqp {self.command}", "files": sorted(set(rel)),
            "written": time.strftime("%Y-%m-%d %H:%M:%S %Z")}, indent=1) + "\n")
