"""The output policy: never delete or replace what is not ours (``docs/bundle.md``, "Output policy").

Standard library only (the bundle writer and the CLI use it before torch or any model loads).

- An existing ``--out`` is replaced only when it is a diffhead bundle (``avatar.json`` with our
  format) of the same prompt and seed, or of another one with ``--overwrite``; an empty folder
  is used as it is; a file, a link or a folder holding anything else is refused, always; so is
  an ``--out`` inside a bundle. Replacing a bundle replaces only what the bundle format names
  (:data:`BUNDLE_NAMES`): whatever else the user keeps in the folder is carried into the new one
  (:func:`foreign_entries`, :func:`retire_old_bundle`).
- What we create beside an output is marked as ours: a bundle being assembled
  (``.NAME.XXXX.tmp``) or set aside while it is replaced (``.NAME.XXXX.old``) holds the marker
  file :data:`MARKER`; the run folder ``NAME.run/`` holds :data:`RUN_MARKER` (an unmarked one
  is never ours, whatever it holds). Only marked things are ever removed, and of a set-aside
  bundle only its bundle files; :func:`recover_leftovers` cleans them up after an interruption and
  restores a set-aside bundle whose replacement never arrived.
- :class:`OutputLock`: one run per output folder. ``fcntl.flock`` is the exclusion (the kernel
  drops it with the process, so a crashed run leaves no stale lock); the lock file carries the
  holder's pid, host and start time for the refusal message.

Refusals raise :class:`OutputError` (a ``ValueError``: the CLI prints one line, exit 2).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from diffhead_formats import layout
from diffhead_formats.jsontext import loads as json_loads
from diffhead_formats.layout import bundle_identity, bundle_meta

__all__ = [
    "OutputError",
    "MARKER",
    "RUN_MARKER",
    "RUN_FILES",
    "BUNDLE_NAMES",
    "bundle_meta",
    "bundle_identity",
    "check_bundle_target",
    "check_file_target",
    "check_file_targets",
    "check_folder_target",
    "claim_folder",
    "foreign_entries",
    "recover_leftovers",
    "remove_marked",
    "retire_old_bundle",
    "check_run_dir",
    "make_run_dir",
    "clean_run_dir",
    "OutputLock",
]

#: inside a temporary or set-aside bundle folder: this folder was made by diffhead's bundle writer
MARKER = ".diffhead-partial"
#: inside ``OUT.run/``: this run folder was made by diffhead
RUN_MARKER = ".diffhead-run"
#: what a run writes into ``OUT.run/`` (a run folder of an earlier version holds only these)
RUN_FILES = frozenset({RUN_MARKER, layout.CHECKPOINT_FILE, layout.PREVIEWS_DIR, "standin", "lock"})
#: the top-level names a bundle writer writes (``docs/bundle.md``); inside ``previews/`` only the
#: images its ``avatar.json`` lists are ours. Anything else in a bundle folder is the user's.
BUNDLE_NAMES = frozenset(
    {
        layout.META_FILE,
        layout.ARRAYS_FILE,
        layout.TEXTURE_FILE,
        layout.LATENT_FILE,
        layout.STATE_FILE,
        layout.PREVIEWS_DIR,
        MARKER,
    }
)


class OutputError(ValueError):
    """An output path holds something that is not ours, or is in use; the message names it."""


def _names(names: list[str], limit: int = 5) -> str:
    """``a, b, c, ... (N entries)``: the first ``limit`` of ``names``."""
    return ", ".join(names[:limit]) + (
        f", ... ({len(names)} entries)" if len(names) > limit else ""
    )


def _listing(folder: Path, limit: int = 3) -> str:
    return _names(sorted(os.listdir(folder)), limit)


def foreign_entries(folder: Path, meta: dict[str, Any] | None = None) -> list[str]:
    """What bundle ``folder`` holds that a bundle writer did not write, as paths relative to it
    (``"notes.txt"``, ``"myrenders"``, ``"previews/shot.png"``), sorted: top-level entries
    outside :data:`BUNDLE_NAMES`, and in ``previews/`` what ``meta`` (its ``avatar.json``, read
    when None) does not list."""
    meta = bundle_meta(folder) if meta is None else meta
    files = (meta or {}).get("files")
    listed = files.get("previews", []) if isinstance(files, dict) else []
    ours = {str(n) for n in listed} if isinstance(listed, list) else set()
    out = [name for name in os.listdir(folder) if name not in BUNDLE_NAMES]
    previews = folder / "previews"
    if previews.is_dir() and not previews.is_symlink():
        out += [
            f"previews/{name}" for name in os.listdir(previews) if f"previews/{name}" not in ours
        ]
    return sorted(out)


def _inside_bundle(out: Path) -> Path | None:
    """The nearest folder above ``out`` (by its name and by the real path) that is a bundle."""
    for candidate in (out, Path(os.path.realpath(out))):
        for parent in candidate.parents:
            if parent.is_dir() and bundle_meta(parent) is not None:
                return parent
    return None


def check_bundle_target(
    out: str | os.PathLike,
    prompt: str | None = None,
    seed: int | None = None,
    overwrite: bool = False,
    flag: str = "--out",
) -> list[str]:
    """Refuse (:class:`OutputError`) a bundle destination that is not ours to replace; return notes
    (a replaced bundle's notes name the user's files it keeps: :func:`foreign_entries`).

    ``prompt`` / ``seed`` None: any bundle may be replaced (the low-level writer's rule).
    Read-only: it may run without the lock.
    """
    out = Path(os.path.abspath(out))  # "." and ".." by their names, as the messages show them
    if out.is_symlink():
        raise OutputError(f"{flag} {out}: is a symbolic link; give the real folder")
    blocking = next((p for p in out.parents if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise OutputError(f"{flag} {out}: {blocking} is a file, not a folder; choose another path")
    host = _inside_bundle(out)
    if host is not None:
        raise OutputError(
            f"{flag} {out}: is inside the diffhead bundle {host}; a bundle never holds another "
            "(and an edit never writes into its source): choose a folder outside it"
        )
    if not out.exists():
        return []
    if not out.is_dir():
        raise OutputError(
            f"{flag} {out}: exists and is a file, not a diffhead bundle folder; choose another path "
            "(diffhead never replaces it, even with --overwrite)"
        )
    if not any(out.iterdir()):
        return []
    meta = bundle_meta(out)
    if meta is None:
        raise OutputError(
            f"{flag} {out}: exists and is not a diffhead bundle (holds {_listing(out)}); choose another "
            "folder (diffhead never deletes it, even with --overwrite)"
        )
    foreign = foreign_entries(out, meta)
    kept = [f"keeping what diffhead did not write in {out}: {_names(foreign)}"] if foreign else []
    if prompt is None:
        return [f"replacing the bundle {out}"] + kept
    old_prompt, old_seed = bundle_identity(meta)
    if (old_prompt, old_seed) != (prompt, seed):
        if not overwrite:
            raise OutputError(
                f"{flag} {out}: holds the avatar of {old_prompt!r} (seed {old_seed}), not of {prompt!r} "
                f"(seed {seed}); one avatar per folder: choose another folder or pass --overwrite"
            )
        return [
            f"--overwrite: replacing the avatar of {old_prompt!r} (seed {old_seed}) in {out}"
        ] + kept
    return [f"replacing the earlier bundle of {prompt!r} (seed {seed}) in {out}"] + kept


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check_file_target(
    path: str | os.PathLike,
    ours: bool | None = None,
    overwrite: bool = False,
    flag: str = "--out",
    inputs: Iterable[str | os.PathLike | None] = (),
) -> None:
    """A single-file output (a video, a report, an OBJ, an embedding): refuse, always, a folder
    or link there and a path that is one of the command's ``inputs`` (its own source is never
    written over, even with ``--overwrite``); refuse an existing file unless it is ``ours`` (one
    we wrote, judged by the caller; None: not judged, any existing file) or ``overwrite``."""
    path = Path(path)
    for source in inputs:
        if source is not None and Path(source).exists() and _same_file(path, Path(source)):
            raise OutputError(
                f"{flag} {path}: is this command's own input {source}; diffhead never writes over "
                "its input: choose another path"
            )
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise OutputError(f"{flag} {path}: exists and is not a file; choose another path")
    if path.exists() and not ours and not overwrite:
        whose = "" if ours is None else " and was not written by diffhead"
        raise OutputError(f"{flag} {path}: exists{whose}; choose another path or pass --overwrite")


def check_file_targets(
    targets: dict[str, str | os.PathLike | None],
    overwrite: bool = False,
    inputs: Iterable[str | os.PathLike | None] = (),
) -> None:
    """:func:`check_file_target` for each of a command's file outputs (``{flag: path}``, None
    for one not asked for), and no two of them the same file."""
    given = {flag: Path(path) for flag, path in targets.items() if path is not None}
    for flag, path in given.items():
        check_file_target(path, overwrite=overwrite, flag=flag, inputs=inputs)
    seen: dict[str, str] = {}
    for flag, path in given.items():
        key = os.path.realpath(path)
        if key in seen:
            raise OutputError(f"{flag} {path}: is also {seen[key]}; give each output its own path")
        seen[key] = flag


def check_folder_target(
    folder: str | os.PathLike, marker: str, what: str, flag: str = "", overwrite: bool = True
) -> bool:
    """A command's output folder: absent, empty, or marked as this command's own (``marker``,
    a file in it); True when it is a marked one (an earlier output: the caller continues or
    replaces it, and only its own names). Refused, always: a file or link there, a folder
    inside or holding a diffhead bundle, and a folder of the user's (not empty, not marked);
    a marked one unless ``overwrite``."""
    folder = Path(os.path.abspath(folder))
    label = f"{flag} {folder}" if flag else str(folder)
    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        raise OutputError(f"{label}: exists and is not a folder; choose another path")
    host = _inside_bundle(folder)
    if host is not None or bundle_meta(folder) is not None:
        raise OutputError(
            f"{label}: is {'inside ' if host is not None else ''}the diffhead bundle "
            f"{host or folder}; choose a folder outside it for the {what}"
        )
    if not folder.exists() or not any(folder.iterdir()):
        return False
    if not (folder / marker).is_file():
        raise OutputError(
            f"{label}: exists and holds {_listing(folder)}, which diffhead did not write (no "
            f"{marker}); choose a new or empty folder for the {what} (diffhead never writes "
            "into it, even with --overwrite)"
        )
    if not overwrite:
        raise OutputError(
            f"{label}: holds earlier {what}; pass --overwrite to replace them (what else you "
            "keep there stays)"
        )
    return True


def claim_folder(folder: str | os.PathLike, marker: str) -> Path:
    """Make ``folder`` (checked by :func:`check_folder_target`) and mark it as ours."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / marker).touch()
    return folder


def _siblings(out: Path, suffix: str) -> list[Path]:
    parent = out.parent if out.parent != Path("") else Path(".")
    if not parent.is_dir():
        return []
    prefix = f".{out.name}."
    return sorted(
        (p for p in parent.iterdir() if p.name.startswith(prefix) and p.name.endswith(suffix)),
        key=lambda p: p.stat().st_mtime if p.exists() else 0,
    )


def remove_marked(folder: Path) -> None:
    """Delete a folder diffhead made that holds :data:`MARKER` (a ``.tmp`` being assembled: all
    of it is ours), the marker last: a deletion cut short still leaves it marked (and so cleaned
    next time), never an unmarked remainder. A set-aside bundle is :func:`retire_old_bundle`'s."""
    for entry in folder.iterdir():
        if entry.name == MARKER:
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()
    (folder / MARKER).unlink(missing_ok=True)
    folder.rmdir()


def retire_old_bundle(old: Path, out: Path) -> list[str]:
    """Finish replacing a bundle: move what the user kept in the set-aside bundle ``old``
    (:func:`foreign_entries`) into its replacement ``out``, then delete ``old``'s bundle files and
    ``old`` itself. Each move is one rename, and the marker goes last, so a process killed half
    way leaves ``old`` marked and the next write (:func:`recover_leftovers`) carries on. An entry
    whose name the new bundle already has stays in ``old``, which is then kept (and named in the
    returned notes): nothing of the user's is deleted or overwritten."""
    meta = bundle_meta(old)
    foreign = foreign_entries(old, meta)
    clashes = []
    for rel in foreign:
        target = out / rel
        if os.path.lexists(target):
            clashes.append(rel)
            continue
        target.parent.mkdir(exist_ok=True)
        os.replace(old / rel, target)
    for name in sorted(BUNDLE_NAMES - {MARKER, "previews"}):
        entry = old / name
        if entry.is_dir() and not entry.is_symlink():
            continue  # not what the writer writes there: the user's, under one of our names
        if entry.exists() or entry.is_symlink():
            entry.unlink()
    previews = old / "previews"
    if previews.is_dir() and not previews.is_symlink():
        for name in os.listdir(previews):
            if f"previews/{name}" not in clashes and (previews / name).is_file():
                (previews / name).unlink()
        if not os.listdir(previews):
            previews.rmdir()
    left = set(os.listdir(old)) - {MARKER}
    if left:
        named = clashes or sorted(left)
        return [
            f"kept {old}: it holds {_names(named)} of yours, whose names the new bundle in {out} also has; "
            "move them by hand"
        ]
    (old / MARKER).unlink(missing_ok=True)
    old.rmdir()
    return []


def recover_leftovers(out: str | os.PathLike) -> list[str]:
    """Clean up after an interrupted bundle write to ``out``; return what was done, as notes.

    A set-aside ``.NAME.*.old`` bundle is put back when ``out`` is missing (a write killed
    between its two renames); other marked ``.old`` bundles are retired into ``out`` (the
    user's files in them moved over: :func:`retire_old_bundle`) and marked ``.tmp`` folders
    removed. Unmarked
    look-alikes (an earlier version's, or the user's) are left alone and named. Call it under
    the output's lock (it renames and deletes).
    """
    out = Path(out)
    notes = []
    olds = [p for p in _siblings(out, ".old") if p.is_dir() and (p / MARKER).is_file()]
    if not out.exists() and not out.is_symlink():
        restorable = [p for p in olds if bundle_meta(p) is not None]
        if restorable:
            keep = restorable[-1]  # the newest
            os.replace(keep, out)
            (out / MARKER).unlink(missing_ok=True)
            olds.remove(keep)
            notes.append(
                f"restored the bundle {out} from {keep.name}, set aside by an interrupted write"
            )
    elif out.is_dir():
        (out / MARKER).unlink(missing_ok=True)  # a write cut short right after its last rename
    for p in olds:
        if out.is_dir() and bundle_meta(out) is not None:
            notes += retire_old_bundle(p, out) or [
                f"finished replacing {out.name}: removed {p.name}, left by an "
                "interrupted write (what you kept in it is in the bundle)"
            ]
        else:
            notes.append(
                f"left alone beside {out.name}: {p.name}, an earlier bundle set aside by an interrupted "
                f"write, since {out.name} is not a bundle now"
            )
    for p in [p for p in _siblings(out, ".tmp") if p.is_dir() and (p / MARKER).is_file()]:
        remove_marked(p)
        notes.append(f"removed {p.name}, left by an interrupted write")
    unmarked = [
        p.name
        for p in _siblings(out, ".old") + _siblings(out, ".tmp")
        if not (p / MARKER).is_file()
    ]
    if unmarked:
        notes.append(
            f"left alone beside {out.name} (not marked as diffhead's): {', '.join(unmarked)}"
        )
    return notes


# -- the run folder --------------------------------------------------------------------------------


def check_run_dir(run_dir: Path) -> None:
    """``OUT.run`` must be absent, empty or ours: marked with :data:`RUN_MARKER`. An unmarked
    one is the user's whatever its entries are called (a ``previews/`` of theirs would otherwise
    be emptied at the end of the run)."""
    if run_dir.is_symlink() or (run_dir.exists() and not run_dir.is_dir()):
        raise OutputError(
            f"{run_dir}: exists and is not diffhead's run folder; move it away (diffhead keeps its "
            "checkpoint there)"
        )
    if run_dir.is_dir() and not (run_dir / RUN_MARKER).is_file() and os.listdir(run_dir):
        legacy = (
            "; if an earlier diffhead made it, mark it as diffhead's with `touch "
            f"{run_dir / RUN_MARKER}`"
            if set(os.listdir(run_dir)) <= RUN_FILES
            else ""
        )
        raise OutputError(
            f"{run_dir}: exists and is not diffhead's run folder (holds {_listing(run_dir)}) "
            f"without its {RUN_MARKER} marker; move it away (diffhead keeps its checkpoint there){legacy}"
        )


def make_run_dir(run_dir: Path) -> bool:
    """Create (or adopt) ``OUT.run`` with its marker; True when this call created the folder."""
    check_run_dir(run_dir)
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / RUN_MARKER).touch()
    return created


def clean_run_dir(run_dir: Path) -> list[str]:
    """Remove what a run wrote into ``OUT.run`` and then the folder, if nothing else is in it;
    an unmarked folder (not ours) is left as it is."""
    if not run_dir.is_dir() or not (run_dir / RUN_MARKER).is_file():
        return []
    for name in sorted(RUN_FILES - {RUN_MARKER, "lock"}):
        entry = run_dir / name
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        elif entry.exists() or entry.is_symlink():
            entry.unlink()
    for name in ("lock", RUN_MARKER):  # the lock file goes while still held (its fd keeps it)
        (run_dir / name).unlink(missing_ok=True)
    rest = os.listdir(run_dir)
    if rest:
        return [
            f"left {run_dir} in place: it also holds {', '.join(sorted(rest)[:3])}, which diffhead did not write"
        ]
    run_dir.rmdir()
    return []


class OutputLock:
    """An exclusive lock on one output, held in ``OUT.run/lock``.

    ``acquire`` refuses (:class:`OutputError`, naming the holder's pid and host) while another
    process holds it. Without ``fcntl`` (Windows) the pid file alone excludes: a lock whose pid
    is not alive on this host is stale and taken over, with a note.
    """

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / "lock"
        self._fd: int | None = None
        self.notes: list[str] = []

    @staticmethod
    def _holder(path: Path) -> dict[str, Any]:
        try:
            return json_loads(path.read_text())
        except (OSError, ValueError):
            return {}

    def _refuse(self, holder: dict[str, Any]) -> None:
        since = (
            time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(holder["start"]))
            if "start" in holder
            else "?"
        )
        raise OutputError(
            f"{self.path}: another diffhead run (pid {holder.get('pid', '?')} on "
            f"{holder.get('host', '?')}, since {since}) is writing this output; wait for it or "
            "choose another --out"
        )

    def acquire(self) -> OutputLock:
        info = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "start": time.time()})
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows
            fcntl = None
        for _ in range(10):  # the holder may remove the file between our open and our lock
            if fcntl is None:  # pragma: no cover
                try:
                    fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o644)
                except FileExistsError:
                    holder = self._holder(self.path)
                    if holder.get("host") == socket.gethostname() and not _alive(holder.get("pid")):
                        self.notes.append(
                            f"took over the stale lock {self.path} of pid {holder.get('pid')}"
                        )
                        self.path.unlink(missing_ok=True)
                        continue
                    self._refuse(holder)
            else:
                fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    os.close(fd)
                    self._refuse(self._holder(self.path))
                try:
                    same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
                except FileNotFoundError:
                    same = False
                if not same:  # we locked a file its holder had just removed: try again
                    os.close(fd)
                    continue
                stale = self._holder(self.path)
                if (
                    stale.get("pid") is not None
                ):  # its holder died without removing it (the flock died with it)
                    self.notes.append(
                        f"took over the lock {self.path} left by pid {stale.get('pid')} "
                        f"on {stale.get('host', '?')}, which no longer holds it"
                    )
            os.ftruncate(fd, 0)
            os.write(fd, info.encode())
            self._fd = fd
            return self
        raise OutputError(f"{self.path}: could not take the lock (it kept changing); try again")

    def check_free(self) -> None:
        """Refuse now if another process holds the lock (read-only: the CLI's early check)."""
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows: the pid file is the lock
            holder = self._holder(self.path)
            if holder and _alive(holder.get("pid")):
                self._refuse(holder)
            return
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError:
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            self._refuse(self._holder(self.path))
        finally:
            os.close(fd)

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                if os.stat(self.path).st_ino == os.fstat(self._fd).st_ino:
                    self.path.unlink()  # still ours: removed while held (a waiting run retries on a new file)
            with contextlib.suppress(OSError):
                os.close(self._fd)  # closing drops the flock
            self._fd = None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _alive(pid: Any) -> bool:
    if not isinstance(pid, int):
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
