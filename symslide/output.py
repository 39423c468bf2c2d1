"""Writing outputs safely: checked before any work, atomic, strict JSON, no clobbered folders.

Every file symslide writes goes through :func:`atomic_write` (a temporary file in the target's
folder, renamed over the target: a reader sees the old file or the new one, never half of one;
the file's mode comes from the umask, as for any new file). JSON goes through
:func:`write_json`, the one JSON writer of every command: strict JSON (``allow_nan=False``), a
non-finite number becomes ``null`` and its JSON pointer is listed under ``"non_finite"``.

Paths are checked before a command starts its work (:func:`check_output_file`,
:func:`check_output_dir`): an output that is a folder, lies under a file, or cannot be created
raises :class:`~symslide.errors.OutputError` naming the option. An output *folder* that holds
files symslide did not write is refused unless ``force``: :class:`OutputFolder` records what a
command wrote in ``DIR/.symslide-manifest.json`` (path, size, SHA-256), so the next run into the
same folder recognizes its own files, and a file the user added or edited stops it.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import math
import os
import stat
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .errors import OutputError

__all__ = [
    "MANIFEST", "NON_FINITE_KEY", "atomic_write", "atomic_write_text", "atomic_write_bytes", "write_json",
    "strict_json", "dumps_strict",
    "check_output_file", "check_output_dir", "OutputFolder", "save_figure", "file_mode",
]

#: The manifest symslide writes into each output folder (relative path -> size and SHA-256).
MANIFEST = ".symslide-manifest.json"
#: Lines appended while a command runs (one per file written), folded into the manifest at its
#: end: a command killed on the way (a campaign is resumable) still leaves its files recognized.
JOURNAL = ".symslide-manifest.journal"
#: Key under which write_json lists the JSON pointers of non-finite numbers it wrote as null.
NON_FINITE_KEY = "non_finite"

_umask_lock = threading.Lock()


def file_mode() -> int:
    """Return the mode of a new regular file under the process umask (``0o666 & ~umask``).

    Read each time (the umask can change); reading it means setting it, so the two calls are
    serialized against this module's other writers.
    """
    with _umask_lock:
        mask = os.umask(0o022)
        os.umask(mask)
    return 0o666 & ~mask


def _in_place(path: Path) -> bool:
    """Tell whether to write ``path`` directly, not through a rename.

    A device, a FIFO, or a stream named by /dev or /proc (``--json /dev/stdout``: renaming over
    it would replace the link, or the file the shell redirected to, behind the shell's back).
    """
    if str(path).startswith(("/dev/", "/proc/")) and os.path.exists(path):
        return True
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def _real_target(path: Path) -> Path:
    # Write through a symlink to the file it names (rename would replace the link itself).
    try:
        return path.resolve() if path.is_symlink() else path
    except OSError:
        return path


def atomic_write(path: str | os.PathLike, write: Callable[[Path], Any]) -> Path:
    """Call ``write(tmp)`` on a temporary file in ``path``'s folder, then rename it to ``path``.

    The folder is created. If ``write`` raises, nothing is left behind and ``path`` is
    unchanged. An existing target that is not a regular file (``/dev/stdout``, a FIFO) is
    written in place instead: a rename would replace the device node.
    """
    if _in_place(Path(path)):
        write(Path(path))
        return Path(path)
    target = _real_target(Path(path))
    if target.is_dir():
        raise OutputError(f"{target}: is a folder, expected a file")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        raise OutputError(f"{target}: cannot write: {exc.strerror or exc}") from None
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, file_mode())
        # Journaled before the rename (the rename keeps size and mtime): a kill between the two
        # leaves the new file recognized, or the old one, which its earlier entry still covers.
        _journal(target, Path(tmp))
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


#: The output folders of the running command (OutputFolder.__enter__ .. __exit__).
_ACTIVE: list["OutputFolder"] = []


def _journal(target: Path, content: Path | None = None) -> None:
    """Append ``target`` to the journal of each active output folder holding it.

    The entry has the size, mtime and hash of ``content`` (default the target itself).
    """
    if not _ACTIVE:
        return
    try:
        full = target.resolve()
    except OSError:
        return
    source = full if content is None else content
    for folder in list(_ACTIVE):
        try:
            rel = full.relative_to(folder.resolved).as_posix()
        except ValueError:
            continue
        try:
            st = os.stat(source)
            line = json.dumps({"path": rel, "size": st.st_size, "mtime_ns": st.st_mtime_ns,
                               "sha256": _sha256(source)}) + "\n"
            with open(folder.path / JOURNAL, "a", encoding="utf-8") as fh:  # O_APPEND: one write, whole lines
                fh.write(line)
        except OSError:
            pass


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding=encoding))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(data))


# --- strict JSON --------------------------------------------------------------------------


def _pointer_part(key: Any) -> str:
    return str(key).replace("~", "~0").replace("/", "~1")


def strict_json(value: Any) -> tuple[Any, list[str]]:
    """``value`` as plain JSON types, non-finite floats as None; and the pointers of those.

    numpy scalars and arrays, tuples, sets, paths and dataclass-like objects with ``to_dict``
    are converted; anything else that JSON cannot hold raises TypeError naming the pointer.
    """
    replaced: list[str] = []

    def conv(v: Any, where: str) -> Any:
        if isinstance(v, np.ndarray):
            v = v.tolist()
        elif isinstance(v, np.generic):
            v = v.item()
        if v is None or isinstance(v, (bool, str)):
            return v
        if isinstance(v, int):
            return v
        if isinstance(v, float):
            if math.isfinite(v):
                return v
            replaced.append(where or "/")
            return None
        if isinstance(v, os.PathLike):
            return os.fspath(v)
        if isinstance(v, dict):
            return {str(k): conv(x, f"{where}/{_pointer_part(k)}") for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [conv(x, f"{where}/{i}") for i, x in enumerate(v)]
        if isinstance(v, (set, frozenset)):
            return [conv(x, f"{where}/{i}") for i, x in enumerate(sorted(v, key=repr))]
        if hasattr(v, "to_dict") and callable(v.to_dict):
            return conv(v.to_dict(), where)
        if isinstance(v, complex):
            raise TypeError(f"{where or '/'}: complex numbers are not JSON")
        raise TypeError(f"{where or '/'}: {type(v).__name__} is not JSON serializable")

    return conv(value, ""), replaced


def dumps_strict(payload: Any, indent: int | None = 2) -> str:
    """Strict JSON text of ``payload``: non-finite numbers as null, listed under ``non_finite``."""
    plain, replaced = strict_json(payload)
    if replaced and isinstance(plain, dict):
        plain[NON_FINITE_KEY] = sorted(set(plain.get(NON_FINITE_KEY) or []) | set(replaced))
    return json.dumps(plain, indent=indent, allow_nan=False) + "\n"


def write_json(path: str | os.PathLike | None, payload: Any, indent: int | None = 2) -> Path | None:
    """Write ``payload`` as JSON, the writer of every symslide command: strict, atomic, umask mode; None: no-op."""
    if path is None or path == "":
        return None
    text = dumps_strict(payload, indent=indent)
    return atomic_write_text(path, text)


def save_figure(fig: Any, path: str | os.PathLike, **kwargs: Any) -> Path:
    """``fig.savefig`` through a temporary file (the format from ``path``'s extension)."""
    fmt = kwargs.pop("format", None) or Path(path).suffix.lstrip(".").lower() or "png"
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format=fmt, **kwargs))


# --- checks before the work ---------------------------------------------------------------


def _existing_ancestor(path: Path) -> Path:
    p = path
    while True:
        if os.path.lexists(p):
            return p
        if p.parent == p:
            return p
        p = p.parent


def _probe_writable(folder: Path, what: str) -> None:
    """Create and remove a file in ``folder``: os.access says yes to root even on /sys."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".symslide-probe.", dir=folder)
    except OSError as exc:
        raise OutputError(f"{what}: cannot create files in {folder}: {exc.strerror or exc}") from None
    os.close(fd)
    try:
        os.unlink(tmp)
    except OSError:
        pass


def _check_parent(path: Path, what: str) -> None:
    anc = _existing_ancestor(path.parent if path.parent != Path("") else Path("."))
    if not anc.is_dir():
        raise OutputError(f"{what}: {anc} is a file, not a folder")
    _probe_writable(anc, what)


def _label(option: str | None, path: Path) -> str:
    return f"{option} {path}" if option else str(path)


def check_output_file(path: str | os.PathLike, option: str | None = None, *,
                      suffixes: Sequence[str] | None = None,
                      inputs: Iterable[str | os.PathLike | None] = ()) -> Path:
    """Check before any work that ``path`` can be written as a file; returns it as a Path.

    Raises OutputError (naming ``option``) if the path is empty, has none of ``suffixes``, is a
    folder, lies under a file, cannot be created, or is one of ``inputs``.
    """
    if path is None or str(path) == "":
        raise OutputError(f"{option or 'output'}: an empty path")
    p = Path(path)
    what = _label(option, p)
    if suffixes is not None and p.suffix.lower() not in tuple(s.lower() for s in suffixes):
        raise OutputError(f"{what}: the extension must be one of {', '.join(suffixes)}, got {p.suffix or 'none'!r}")
    if _in_place(p):
        if not os.access(p, os.W_OK):
            raise OutputError(f"{what}: not writable")
        return p
    target = _real_target(p)
    if target.is_dir():
        raise OutputError(f"{what}: is a folder, expected a file")
    if os.path.lexists(target) and not target.is_file():
        raise OutputError(f"{what}: exists and is not a regular file (a dangling link?)")
    if target.is_file() and not os.access(target, os.W_OK):
        # A rename would still replace it, but the user marked it read-only: say so.
        raise OutputError(f"{what}: the file is read-only")
    _check_parent(target, what)
    for src in inputs:
        if src is None:
            continue
        try:
            same = Path(src).resolve() == target.resolve()
        except OSError:
            same = False
        if same:
            raise OutputError(f"{what}: is also another input or output of this command; refusing to "
                              "overwrite it")
    return p


def _manifest_path(folder: Path) -> Path:
    return folder / MANIFEST


def _load_manifest(folder: Path) -> dict[str, list[dict]]:
    """Return, per file, the versions symslide wrote.

    The manifest's entry and those of the journal of a run that did not finish (any of them
    identifies the file as symslide's).
    """
    out: dict[str, list[dict]] = {}
    try:
        raw = json.loads(_manifest_path(folder).read_text(encoding="utf-8"))
        files = raw.get("files") if isinstance(raw, dict) else None
        if isinstance(files, dict):
            out.update({k: [v] for k, v in files.items() if isinstance(v, dict)})
    except (OSError, ValueError):
        pass
    try:
        lines = (folder / JOURNAL).read_text(encoding="utf-8").splitlines()
    except (OSError, ValueError):
        lines = []
    for line in lines:
        try:
            entry = json.loads(line)
            out.setdefault(str(entry["path"]), []).append({k: entry[k] for k in ("size", "mtime_ns", "sha256")})
        except (ValueError, KeyError, TypeError):
            continue  # a line torn by a kill
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _walk(folder: Path) -> dict[str, os.stat_result]:
    out: dict[str, os.stat_result] = {}
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        for name in sorted(files):
            full = Path(root) / name
            rel = full.relative_to(folder).as_posix()
            if rel in (MANIFEST, JOURNAL) or (name.startswith(".") and name.endswith(".tmp")):
                continue
            try:
                out[rel] = os.lstat(full)
            except OSError:
                continue
    return out


def _matches(rel: str, patterns: Sequence[str]) -> bool:
    return any(fnmatch.fnmatch(rel, pat) for pat in patterns)


def _ours(rel: str, st: os.stat_result, entries: list[dict] | None, folder: Path) -> bool:
    """Whether the file is one of the versions symslide recorded (size, then mtime or hash)."""
    sized = [e for e in entries or () if e.get("size") == st.st_size]
    if any(e.get("mtime_ns") == st.st_mtime_ns for e in sized):
        return True
    if not sized:
        return False
    try:
        digest = _sha256(folder / rel)
    except OSError:
        return False
    return any(e.get("sha256") == digest for e in sized)


def foreign_files(folder: str | os.PathLike, ignore: Sequence[str] = ()) -> list[str]:
    """Files in ``folder`` (recursively) that its manifest does not list as symslide's, unchanged."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    manifest = _load_manifest(folder)
    return [rel for rel, st in _walk(folder).items()
            if not _matches(rel, ignore) and not _ours(rel, st, manifest.get(rel), folder)]


def check_output_dir(path: str | os.PathLike, option: str | None = None, *, force: bool = False,
                     ignore: Sequence[str] = ()) -> Path:
    """Check before any work that ``path`` can be used as an output folder; returns it.

    Raises OutputError (naming ``option``) if it is a file, lies under a file, cannot be
    created or written, or (unless ``force``) holds files symslide did not write: files not in
    its manifest, or changed since (``ignore``: patterns of files a build adds, left alone).
    """
    if path is None or str(path) == "":
        raise OutputError(f"{option or 'output folder'}: an empty path")
    p = Path(path)
    what = _label(option, p)
    if os.path.lexists(p) and not p.is_dir():
        raise OutputError(f"{what}: is a file, expected a folder")
    if p.is_dir():
        _probe_writable(p, what)
        if not force:
            foreign = foreign_files(p, ignore)
            if foreign:
                shown = ", ".join(foreign[:4]) + (f" and {len(foreign) - 4} more" if len(foreign) > 4 else "")
                raise OutputError(
                    f"{what}: holds files symslide did not write, or changed since ({shown}); they could be "
                    "overwritten. Use a new or empty folder, or pass --force to write there anyway")
    else:
        _check_parent(p, what)
    return p


class OutputFolder:
    """An output folder checked up front; on exit (also after a failure) its manifest is updated.

    The manifest lists the files this run wrote or changed, and those of earlier runs still
    unchanged; files that were there before, untouched and foreign stay foreign.
    """

    def __init__(self, path: str | os.PathLike, option: str | None = None, *, force: bool = False,
                 ignore: Sequence[str] = ()):
        self.path = check_output_dir(path, option, force=force, ignore=ignore)
        self.ignore = tuple(ignore)
        self._before = {rel: (st.st_size, st.st_mtime_ns) for rel, st in _walk(self.path).items()} \
            if self.path.is_dir() else {}

    def __enter__(self) -> "OutputFolder":
        self.resolved = self.path.resolve()
        _ACTIVE.append(self)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self in _ACTIVE:
            _ACTIVE.remove(self)
        self.write_manifest()  # the exception, if any, propagates

    def write_manifest(self) -> None:
        """Write the folder's manifest: the files this run wrote, and earlier runs' still unchanged."""
        if not self.path.is_dir():
            return
        old = _load_manifest(self.path)
        entries: dict[str, dict] = {}
        for rel, st in _walk(self.path).items():
            if _matches(rel, self.ignore) or stat.S_ISLNK(st.st_mode):
                continue
            written = self._before.get(rel) != (st.st_size, st.st_mtime_ns)
            if written or _ours(rel, st, old.get(rel), self.path):
                try:
                    digest = _sha256(self.path / rel)
                except OSError:
                    continue
                entries[rel] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": digest}
        payload = {"written_by": "symslide", "note": "files symslide wrote here; others make it refuse the "
                                                     "folder unless --force", "files": entries}
        try:
            write_json(_manifest_path(self.path), payload, indent=1)
            (self.path / JOURNAL).unlink(missing_ok=True)
        except OSError:
            pass
