"""Result folders: checked before any compute, written atomically, never overwritten without `force`, with a manifest.

A run writes every file into a hidden staging folder next to its results (`<out>/.<name>.partial-<pid>/`,
same file system), and only when it has finished moves each file into place with `os.replace`
(atomic per file) and then marks its entry in `<out>/manifest.json` `complete`. The manifest is the
commit record: an entry says `running` while the run is going, `complete` when every file is in place,
`interrupted` (SIGINT / KeyboardInterrupt) or `failed` (with the error) otherwise; an interrupted or
failed run leaves the folder's earlier files untouched and its staging folder removed. A process killed
outright (SIGKILL, power loss) leaves `running`. Each entry records the command line, the package
version, the scenario's hashes, and the start and end times (UTC).

An existing result of the same name (a manifest entry of any status, or the result file itself) is
never overwritten unless `force=True` (`qpclbf run/tune/reproduce --force`).
"""

import contextlib
import datetime
import fcntl
import hashlib
import json
import os
import shlex
import shutil
import signal
import sys
import tempfile
import threading
from pathlib import Path

from .._interrupt import raise_if_interrupted

MANIFEST = "manifest.json"
_UMASK = os.umask(0o022)
os.umask(_UMASK)


class ResultExistsError(ValueError):
    """The output folder already holds a result of this name and `force` was not given."""


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def prepare_out_dir(path, flag: str = "--out") -> Path:
    """Create `path` (with parents) and check that files can be written into it, before any compute.

    Raises:
        ValueError: For a path that is a file, or a folder that cannot be created or written.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {str(path)!r} is a file, not a folder: give a folder (it is created if missing).")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        reason = err.strerror or err
        raise ValueError(f"{flag} {str(path)!r}: cannot create the folder ({reason}): give a writable folder.") from None
    try:
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-"):
            pass
    except OSError as err:
        reason = err.strerror or err
        raise ValueError(f"{flag} {str(path)!r}: the folder is not writable ({reason}): give a writable folder.") from None
    return path


def atomic_write_text(path, text: str) -> Path:
    """Write `text` to a temporary file beside `path`, then rename it onto `path` (readers see old or new, never half)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes it owner-only; a result file gets the usual permissions
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


@contextlib.contextmanager
def _locked_manifest(out_dir: Path):
    # Several processes may run into one folder (e.g. `qpclbf run` twice): read-modify-write under a lock.
    with open(out_dir / ".manifest.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        path = out_dir / MANIFEST
        try:
            manifest = json.loads(path.read_text()) if path.exists() else {}
        except (OSError, json.JSONDecodeError):
            manifest = {}
        manifest.setdefault("format", 1)
        manifest.setdefault("results", {})
        yield manifest
        atomic_write_text(path, json.dumps(manifest, indent=1) + "\n")


def read_manifest(out_dir) -> dict:
    """The folder's manifest (`{"format": 1, "results": {name: entry}}`), empty when there is none."""
    path = Path(out_dir) / MANIFEST
    return json.loads(path.read_text()) if path.exists() else {"format": 1, "results": {}}


def existing_result(out_dir, name: str, files=()) -> str | None:
    """A sentence describing the result `name` already in `out_dir` (its manifest entry or one of `files`), or None."""
    out_dir = Path(out_dir)
    entry = read_manifest(out_dir).get("results", {}).get(name)
    if entry is not None:
        return f"status {entry.get('status')}, started {entry.get('started')}"
    present = [f for f in files if (out_dir / f).exists()]
    return f"file {present[0]}" if present else None


def refuse_existing(out_dir, name: str, files=(), force: bool = False, flag: str = "--out") -> None:
    """Raise `ResultExistsError` if `out_dir` holds a result `name` and not `force`."""
    if force:
        return
    found = existing_result(out_dir, name, files)
    if found is not None:
        raise ResultExistsError(f"{flag} {str(out_dir)!r} already holds a result of {name!r} ({found}): "
                                f"pass --force (force=True) to overwrite it, or choose another {flag}.")


def scenario_hashes(block: dict, source=None) -> dict:
    """SHA-256 of the scenario as run (canonical JSON of `block`) and of its source file when there is one."""
    canonical = json.dumps(block, sort_keys=True, default=str).encode()
    out = {"scenario_sha256": hashlib.sha256(canonical).hexdigest()}
    if source is not None and Path(source).is_file():
        out["scenario_file_sha256"] = hashlib.sha256(Path(source).read_bytes()).hexdigest()
    return out


def _set_entry(out_dir: Path, name: str, **fields):
    with _locked_manifest(out_dir) as manifest:
        entry = manifest["results"].get(name, {})
        entry.update(fields)
        manifest["results"][name] = entry


@contextlib.contextmanager
def _sigint_ignored():
    # The commit (moving files, marking complete) takes milliseconds and must not be cut in half by
    # Ctrl-C; a SIGINT that arrives then is ignored (the run is complete). Only the main thread can set handlers.
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


@contextlib.contextmanager
def result_run(out_dir, name: str, *, files=(), force: bool = False, command: str | None = None, info: dict | None = None):
    """Stage one result in `out_dir`: yields the staging folder to write into; commits atomically on success.

    Args:
        out_dir: The output folder (created and checked by `prepare_out_dir`).
        name: The result's name (manifest key), e.g. the scenario's name or "report".
        files: Result files whose presence (without a manifest entry) also counts as an existing result.
        force: Overwrite an existing result.
        command: The command line to record (default: this process's `sys.argv`).
        info: Extra fields for the manifest entry (scenario hashes, quick, ...).

    Raises:
        ValueError: For an unusable `out_dir`; `ResultExistsError` for an existing result without `force`.
    """
    from .. import __version__

    out_dir = prepare_out_dir(out_dir)
    refuse_existing(out_dir, name, files, force)
    previous = read_manifest(out_dir).get("results", {}).get(name)
    if command is None:
        command = shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])
    entry = {"status": "running", "command": command,
             "package_version": __version__, "started": _now(), "finished": None, "pid": os.getpid(), **(info or {})}
    if previous is not None:  # the last complete run, whose files stay in place until this one completes
        last_complete = previous if previous.get("status") == "complete" else previous.get("previous")
        if last_complete is not None:
            entry["previous"] = {k: last_complete.get(k) for k in ("status", "started", "finished", "command")}
    with _locked_manifest(out_dir) as manifest:
        manifest["results"][name] = entry
    staging = out_dir / f".{name}.partial-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        yield staging
        raise_if_interrupted()  # a Ctrl-C that compiled code swallowed during the run: never commit it as complete
        with _sigint_ignored():
            written = []
            for path in sorted(p for p in staging.rglob("*") if p.is_file()):
                relative = path.relative_to(staging)
                (out_dir / relative).parent.mkdir(parents=True, exist_ok=True)
                os.replace(path, out_dir / relative)
                written.append(str(relative))
            _set_entry(out_dir, name, status="complete", finished=_now(), files=written)
    except KeyboardInterrupt:
        _set_entry(out_dir, name, status="interrupted", finished=_now())
        raise
    except BaseException as err:
        _set_entry(out_dir, name, status="failed", finished=_now(), error=f"{type(err).__name__}: {err}"[:2000])
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
