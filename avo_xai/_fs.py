"""Safe file and folder output.

* :func:`atomic_file` and :func:`atomic_dir` write to a temporary sibling and rename it into
  place at the end, so a failed run never leaves a half-written result.
* :func:`check_output_dir` and :func:`check_output_file` are the checks every command runs on
  its ``--out`` before any work: the output must be writable, must not be, contain or lie inside
  an input, an existing folder is replaced only when it is an earlier avo-xai result, and an
  existing file only when it is an earlier avo-xai output of the same kind (:data:`FILE_KINDS`),
  recognised by the metadata avo-xai writes into it (:func:`file_kind`), never by its name.
  :func:`atomic_dir` and :func:`atomic_file` (given a ``kind``) repeat the replace rule when they
  rename, so the library API cannot destroy a folder or file that avo-xai did not write either.
* Temporary folders carry their owner (process id and host) in their name, so that the ones a
  killed process left behind are recognised and removed by the next write of the same output.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import mmap
import os
import re
import secrets
import shutil
import socket
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

from avo_xai.errors import OutputError

# errors of the storage itself (full, read-only, failing), not of the code that writes: raised
# inside a writing block, they are reported as one line naming the output
_STORAGE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO, errno.EFBIG}


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _host() -> str:
    """This machine's name as it appears in temporary folder names (letters, digits, dashes)."""
    return re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:40] or "host"


def _owner() -> str:
    return f"{os.getpid()}@{_host()}"


# what follows ".NAME." in the name of a temporary folder of output NAME:
#   PID@HOST.RANDOM.partial  the folder being written (atomic_dir's mkdtemp)
#   old-PID@HOST.RANDOM      the previous result, moved aside while the new one is renamed in
_PARTIAL_RE = re.compile(r"(\d+)@([A-Za-z0-9-]+)\.[A-Za-z0-9_]+\.partial")
_OLD_RE = re.compile(r"old-(\d+)@([A-Za-z0-9-]+)\.[A-Za-z0-9_]+")
_LEGACY_OLD_RE = re.compile(r"old-(\d+)()")  # the name before owners carried a host


def _reason(err: OSError) -> str:
    where = f"{err.filename}: " if err.filename else ""
    return f"{where}{err.strerror or err}"


def _normalise(path: str | os.PathLike) -> Path:
    """An absolute path with symbolic links resolved, so that '.', '..' and links compare equal."""
    return Path(os.path.abspath(Path(path).expanduser())).resolve()


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return True  # not a process id we wrote: never treat it as dead
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # alive, owned by another user
    except OSError:
        return True
    return True


def remove_stale_partials(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary folders of output ``path`` that a killed process left beside it.

    Only ``.NAME.PID@HOST.*.partial`` and ``.NAME.old-PID@HOST.*`` folders whose host is this
    machine and whose process no longer exists are touched (also ``.NAME.old-PID``, the name
    earlier versions gave the previous result, whose host is taken to be this one); those of live
    processes, of other hosts (a shared file system) and of unknown owners stay. A previous
    result moved aside by a process killed before it renamed the new one in is put back at
    ``path`` when nothing is there, not removed. Returns the folders removed.
    """
    path = _normalise(path)
    prefix, host, removed = f".{path.name}.", _host(), []
    try:
        entries = sorted(path.parent.iterdir(), key=lambda e: ".old-" not in e.name)  # old ones first
    except OSError:
        return removed
    for entry in entries:
        if not entry.name.startswith(prefix) or entry.is_symlink() or not entry.is_dir():
            continue
        rest = entry.name[len(prefix):]
        match = _PARTIAL_RE.fullmatch(rest) or _OLD_RE.fullmatch(rest) or _LEGACY_OLD_RE.fullmatch(rest)
        if match is None or (match.group(2) or host) != host or _pid_alive(int(match.group(1))):
            continue
        if rest.startswith("old-") and not (path.exists() or path.is_symlink()):
            try:
                os.replace(entry, path)  # the only copy of the previous result: restore it
                continue
            except OSError:
                if not path.exists():
                    continue  # could not restore it: keep it rather than lose it
        shutil.rmtree(entry, ignore_errors=True)
        if not entry.exists():
            removed.append(entry)
    return removed


def _relation(out: Path, other: Path) -> str | None:
    """How ``out`` relates to the input ``other``: 'is', 'contains', 'lies inside' or None."""
    if out == other:
        return "is"
    if out in other.parents:
        return "contains"
    if not other.is_file() and other in out.parents:  # a missing input folder (a cache) counts too
        return "lies inside"
    return None


def _check_inputs(out: Path, inputs: Sequence[str | os.PathLike | None], what: str) -> None:
    for given in inputs:
        if given is None or not str(given).strip():
            continue
        other = _normalise(given)
        rel = _relation(out, other)
        if rel is not None:
            raise OutputError(f"{what} {out} {rel} {other}, an input of this run; writing there would destroy "
                              "input data: give an output path apart from the inputs")


def _check_replaceable(path: Path, kind: str | None, what: str) -> None:
    """Refuse to replace ``path`` unless it is missing, an empty folder, or an avo-xai result
    (of ``kind``, when given)."""
    from avo_xai.results import MANIFEST, result_kind

    if not path.exists() and not path.is_symlink():
        return
    if not path.is_dir():
        raise OutputError(f"{what} {path} is a file, not a folder; give a new folder for the results")
    try:
        empty = next(path.iterdir(), None) is None
    except OSError as err:
        raise OutputError(f"{what} {path} cannot be read ({_reason(err)}); give a new folder for the results") from None
    if empty:
        return
    found = result_kind(path)
    if found is None:
        has = "whose manifest.json is not an avo-xai manifest" if (path / MANIFEST).exists() else \
            f"without a {MANIFEST}"
        raise OutputError(f"{what} {path} is a non-empty folder {has}, so not an avo-xai result that may be "
                          "replaced; give a new or empty folder, or remove this one yourself")
    if kind is not None and found != kind:
        raise OutputError(f"{what} {path} holds a {found} result, which a {kind} run does not replace; give "
                          "another folder, or remove this one yourself")


def _probe_writable(folder: Path, out: Path, what: str) -> None:
    """Create and remove a temporary file in ``folder``: the only sure test (root ignores modes;
    read-only mounts and immutable folders refuse even root)."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".avo-xai-write-test.", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:  # the probe's own name would only confuse: give the reason alone
        raise OutputError(f"{what} {out} cannot be written ({err.strerror or err}); give a writable "
                          "location") from None


def _prepare_parent(out: Path, what: str) -> None:
    if out.parent == out:
        raise OutputError(f"{what} {out} is the root of the file system; give a new folder for the results")
    blocker = next((a for a in out.parents if a.exists() and not a.is_dir()), None)
    if blocker is not None:  # mkdir would say "File exists", which hides the cause
        raise OutputError(f"{what} {out} cannot be created: {blocker} is a file, not a folder; give a writable "
                          "location")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"{what} {out} cannot be created ({_reason(err)}); give a writable location") from None
    _probe_writable(out.parent, out, what)


def check_output_dir(out: str | os.PathLike, inputs: Sequence[str | os.PathLike | None] = (),
                     kind: str | None = None, what: str = "--out") -> Path:
    """Check a result folder before any work; returns it as an absolute path.

    Raises :class:`OutputError` (one line naming the path) when ``out`` is, contains or lies
    inside one of ``inputs`` (data roots, mask folders, checkpoint files, caches), is or contains
    the current folder, is a file, is a non-empty folder that is not an avo-xai result (of
    ``kind``, when given), or cannot be written. First removes the temporary folders that killed
    runs left beside ``out`` (see :func:`remove_stale_partials`); creates the parent folder.
    """
    path = _normalise(out)
    remove_stale_partials(path)  # first: it may put a previous result back at path
    _check_inputs(path, inputs, what)
    cwd = _normalise(os.getcwd())
    if path == cwd or path in cwd.parents:
        raise OutputError(f"{what} {out} is {'' if path == cwd else 'above '}the current folder {cwd}, which a new "
                          "result would replace; give a new folder, e.g. runs/NAME")
    _check_replaceable(path, kind, what)
    _prepare_parent(path, what)
    if path.is_dir():
        _probe_writable(path, path, what)  # an immutable folder cannot be renamed away either
    return path


def check_output_file(out: str | os.PathLike, inputs: Sequence[str | os.PathLike | None] = (),
                      what: str = "--out", kind: str | None = None) -> Path:
    """Check a single output file before any work; returns it as an absolute path.

    Raises :class:`OutputError` when ``out`` is one of the input files (also through a link),
    lies inside an input folder, is a folder, exists and is not an earlier avo-xai output of
    ``kind`` (one of :data:`FILE_KINDS`; without a kind every existing file is refused, see
    :func:`check_replaceable_file`), or its folder cannot be written.
    """
    path = _normalise(out)
    for given in inputs:
        if given is None or not str(given).strip():
            continue
        other = _normalise(given)
        same = path == other
        if not same and path.exists() and other.exists():
            with contextlib.suppress(OSError):
                same = os.path.samefile(path, other)
        if same:
            raise OutputError(f"{what} {out} is the input file {other}; writing it would destroy that input: "
                              "give another file name")
        if not other.is_file() and other in path.parents:
            raise OutputError(f"{what} {out} lies inside {other}, an input of this run; give an output path "
                              "apart from the inputs")
    if path.is_dir():
        raise OutputError(f"{what} {out} is a folder; give a file name")
    check_replaceable_file(out, kind, what)
    _prepare_parent(path, what)
    return path


# -- single output files: what wrote an existing file -------------------------------------------
#: the kinds of single file avo-xai writes, as messages name them
FILE_KINDS = {
    "checkpoint": "an avo-xai checkpoint",
    "training-state": "an avo-xai training state",
    "training-history": "an avo-xai training history",
    "onnx": "an avo-xai ONNX export",
    "html-report": "an avo-xai HTML report",
    "metrics-json": "an avo-xai metrics JSON file",
}
#: the key under which avo-xai names the kind of a file it wrote: in a JSON object, in an ONNX
#: model's metadata_props, in the comment that follows an HTML report's doctype
OUTPUT_KEY = "avo_xai_output"
#: the ``format`` entry of the torch files avo-xai writes (the checkpoint's is checkpoint.FORMAT)
CHECKPOINT_FORMAT = "avo-xai-checkpoint"
TRAINING_STATE_FORMAT = "avo-xai-training-state"
#: what recognises the files earlier versions wrote before they carried a marker
_LEGACY_STATE_KEYS = frozenset({"settings", "model", "optimizer", "epoch", "best", "best_epoch", "since_best",
                                "history", "torch_rng"})
_LEGACY_METRICS_KEYS = frozenset({"gt_file", "est_file", "t_rel_percent", "ate_rmse_m"})
_LEGACY_EPOCH_KEYS = frozenset({"epoch", "val_loss", "seconds"})
_LEGACY_ONNX_IO = (["pair", "h", "c"], ["xi", "h_out", "c_out"])  # the recurrent step's interface
_LEGACY_HTML_FOOTER = b"<footer>Generated by avo-xai "
_HTML_MARKER_RE = re.compile(rb"<!--\s*" + OUTPUT_KEY.encode() + rb":\s*([a-z-]+)")
_SNIFF = 4096  # bytes read from the start (and, for an HTML report, the end) of a file
_MAX_JSON = 16 << 20  # larger JSON files are not avo-xai's small records


def html_marker(kind: str = "html-report") -> str:
    """The comment that marks an HTML page as an avo-xai output of ``kind`` (after the doctype)."""
    return f"<!-- {OUTPUT_KEY}: {kind} (written by avo-xai; a later avo-xai report may replace this file) -->"


def mark_html(page: str, kind: str = "html-report") -> str:
    """``page`` with :func:`html_marker` right after its doctype (a comment before the doctype
    would put browsers into quirks mode), or at its start when it has none."""
    stripped = page.lstrip()
    if stripped[:9].lower() == "<!doctype" and ">" in stripped:
        end = stripped.index(">") + 1
        return f"{stripped[:end]}\n{html_marker(kind)}{stripped[end:]}"
    return f"{html_marker(kind)}\n{page}"


def file_kind(path: str | os.PathLike) -> str | None:
    """The kind (a key of :data:`FILE_KINDS`) of the avo-xai output at ``path``, read from the
    metadata avo-xai writes into it; None for a file avo-xai did not write (or cannot tell).

    Torch files are read weights-only (no code runs) and memory-mapped; ONNX files are scanned
    for their metadata without loading the graph. Raises ``OSError`` when the file cannot be read.
    """
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(_SNIFF)
    if head.startswith(b"PK\x03\x04"):  # a zip archive: torch.save's format
        return _torch_kind(path)
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if text[:1] == b"<":
        return _html_kind(path, head)
    if text[:1] in (b"{", b"["):
        return _json_kind(path)
    return _onnx_kind(path)


def _torch_kind(path: Path) -> str | None:
    import torch

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:  # not torch's, damaged, or objects weights-only loading refuses: foreign
        return None
    if not isinstance(payload, dict):
        return None
    fmt = payload.get("format")
    if fmt == CHECKPOINT_FORMAT:
        return "checkpoint"
    if fmt == TRAINING_STATE_FORMAT or (fmt is None and _LEGACY_STATE_KEYS <= payload.keys()):
        return "training-state"
    return None


def _html_kind(path: Path, head: bytes) -> str | None:
    found = _HTML_MARKER_RE.search(head)
    if found:
        kind = found.group(1).decode()
        return kind if kind in FILE_KINDS else None
    if not head.lstrip().lower().startswith(b"<!doctype html>"):
        return None
    with open(path, "rb") as fh:  # a report of an earlier version: its footer
        fh.seek(max(0, os.fstat(fh.fileno()).st_size - _SNIFF))
        tail = fh.read()
    return "html-report" if _LEGACY_HTML_FOOTER in tail else None


def _json_kind(path: Path) -> str | None:
    if path.stat().st_size > _MAX_JSON:
        return None
    try:
        value = json.loads(path.read_bytes())
    except ValueError:
        return None
    if isinstance(value, dict):
        kind = value.get(OUTPUT_KEY)
        if isinstance(kind, str):
            return kind if kind in FILE_KINDS else None
        return "metrics-json" if _LEGACY_METRICS_KEYS <= value.keys() else None
    if isinstance(value, list) and value and all(isinstance(v, dict) and _LEGACY_EPOCH_KEYS <= v.keys()
                                                 for v in value):
        return "training-history"  # the bare list of epoch records of earlier versions
    return None


def _varint(buf, pos: int) -> tuple[int, int]:
    """A protobuf varint at ``pos``: (value, position after it)."""
    value = shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise ValueError("truncated varint")
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, pos
        shift += 7


def _fields(buf, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """The fields of the protobuf message in ``buf[start:end]``: (number, start, end) of each
    length-delimited one; other wire types are checked and skipped. Raises ``ValueError`` where
    the bytes are not a protobuf message."""
    pos = start
    while pos < end:
        tag, pos = _varint(buf, pos)
        number, wire = tag >> 3, tag & 7
        if number == 0:
            raise ValueError("field number 0")
        if wire == 0:
            _, pos = _varint(buf, pos)
        elif wire in (1, 5):
            pos += 8 if wire == 1 else 4
        elif wire == 2:
            size, pos = _varint(buf, pos)
            if pos + size > end:
                raise ValueError("field past the end")
            yield number, pos, pos + size
            pos += size
        else:
            raise ValueError(f"wire type {wire}")
    if pos != end:
        raise ValueError("field past the end")


def _strings(buf, start: int, end: int, numbers: tuple[int, ...]) -> dict[int, str]:
    return {n: bytes(buf[a:b]).decode("utf-8") for n, a, b in _fields(buf, start, end) if n in numbers}


def _onnx_kind(path: Path) -> str | None:
    """An ONNX model's (ModelProto) kind: its metadata_props (field 14) entry OUTPUT_KEY, or, for
    the exports of earlier versions, producer "pytorch" (field 2) and the recurrent step's
    inputs and outputs (graph, field 7: input 11, output 12, each a ValueInfoProto named in 1)."""
    if path.stat().st_size == 0:
        return None
    with open(path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as buf:
        try:
            props, producer, io = {}, None, ([], [])
            for number, a, b in _fields(buf, 0, len(buf)):
                if number == 14:
                    entry = _strings(buf, a, b, (1, 2))
                    props[entry.get(1, "")] = entry.get(2, "")
                elif number == 2:
                    producer = bytes(buf[a:b]).decode("utf-8")
                elif number == 7:
                    for n, c, d in _fields(buf, a, b):
                        if n in (11, 12):
                            io[n - 11].append(_strings(buf, c, d, (1,)).get(1, ""))
        except (ValueError, UnicodeDecodeError):
            return None
    if OUTPUT_KEY in props:
        return props[OUTPUT_KEY] if props[OUTPUT_KEY] in FILE_KINDS else None
    return "onnx" if producer == "pytorch" and tuple(io) == _LEGACY_ONNX_IO else None


def check_replaceable_file(out: str | os.PathLike, kind: str | None, what: str = "output file") -> None:
    """Refuse (:class:`OutputError`, one line naming ``out``) to replace an existing file unless
    it is empty or an earlier avo-xai output of ``kind``, as :func:`file_kind` recognises it.
    Without a ``kind`` every existing non-empty file is refused. A missing file passes."""
    if kind is not None and kind not in FILE_KINDS:
        raise ValueError(f"unknown output file kind {kind!r}; one of {', '.join(FILE_KINDS)}")
    given = Path(out).expanduser()
    fix = "give a new file name, or remove that file yourself"
    if given.is_symlink() and not given.exists():
        raise OutputError(f"{what} {out} is a link to a missing file; give a new file name, or remove the link "
                          "yourself")
    if not given.exists():
        return
    try:
        if given.stat().st_size == 0:
            return  # nothing to lose
        found = file_kind(given) if kind is not None else None
    except OSError as err:
        raise OutputError(f"{what} {out} exists and cannot be read ({err.strerror or err}), so avo-xai does not "
                          f"replace it; {fix}") from None
    if kind is None:
        raise OutputError(f"{what} {out} exists; {fix}")
    if found == kind:
        return
    if found is None:
        raise OutputError(f"{what} {out} exists and is not {FILE_KINDS[kind]} (avo-xai did not write it), so it is "
                          f"not replaced; {fix}")
    raise OutputError(f"{what} {out} holds {FILE_KINDS[found]}, not {FILE_KINDS[kind]}, so it is not replaced; "
                      f"{fix}")


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, mode: str = "w", *, kind: str | None = None, what: str = "output file",
                **open_kwargs) -> Iterator:
    """Open a temporary sibling of ``path`` for writing; rename it over ``path`` on success.

    With a ``kind`` (one of :data:`FILE_KINDS`) an existing ``path`` is replaced only when it is
    an earlier avo-xai output of that kind (:func:`check_replaceable_file`), checked before the
    block runs and again at the rename. A location that cannot be written (read-only, full,
    under a regular file) raises :class:`OutputError` naming ``path`` instead of a bare ``OSError``.
    """
    path = Path(path)
    if kind is not None:
        check_replaceable_file(path, kind, what)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
    except OSError as err:
        raise OutputError(f"cannot write {path} ({_reason(err)}); give a writable location") from None
    try:
        try:
            with open(tmp, mode, **open_kwargs) as fh:
                yield fh
        except OSError as err:
            if err.errno not in _STORAGE_ERRNOS:
                raise
            raise OutputError(f"cannot write {path} ({_reason(err)}); give a writable location") from None
        if kind is not None:
            check_replaceable_file(path, kind, what)  # it may have appeared or changed meanwhile
        try:
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would hide results from other users
            os.replace(tmp, path)
        except OSError as err:
            raise OutputError(f"cannot write {path} ({_reason(err)}); give a writable location") from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _new_kind(tmp: Path) -> str | None:
    from avo_xai.results import result_kind

    return result_kind(tmp)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, overwrite: bool = True, what: str = "output folder") -> Iterator[Path]:
    """Yield a temporary sibling folder of ``path``; move it to ``path`` when the block succeeds.

    On failure the temporary folder is removed and an existing ``path`` is left untouched. An
    existing ``path`` is replaced only when it is empty or an avo-xai result (with a
    ``manifest.json``) of the kind the new folder's manifest names; anything else raises
    :class:`OutputError`, before the block runs and again at the rename.
    """
    path = _normalise(path)
    remove_stale_partials(path)  # first: it may put a previous result back at path
    _check_replaceable(path, None, what)
    _prepare_parent(path, what)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.{_owner()}.", suffix=".partial", dir=path.parent))
    except OSError as err:
        raise OutputError(f"{what} {path} cannot be written ({_reason(err)}); give a writable location") from None
    try:
        try:
            yield tmp
        except OSError as err:
            if err.errno not in _STORAGE_ERRNOS:
                raise
            raise OutputError(f"{what} {path} cannot be written ({_reason(err)}); give a writable location") from None
        if path.exists() or path.is_symlink():
            if not overwrite:
                raise OutputError(f"{what} {path} exists; give a new folder")
            _check_replaceable(path, _new_kind(tmp), what)  # it may have changed while the block ran
        try:
            _move_into_place(tmp, path)
        except OSError as err:
            raise OutputError(f"{what} {path} cannot be written ({_reason(err)}); give a writable location") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _move_into_place(tmp: Path, path: Path) -> None:
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700
    if not (path.exists() or path.is_symlink()):
        # a folder created meanwhile is replaced only if empty: rename refuses a non-empty one
        os.replace(tmp, path)
        return
    old = path.with_name(f".{path.name}.old-{_owner()}.{secrets.token_hex(4)}")
    os.replace(path, old)
    try:
        os.replace(tmp, path)
    except BaseException:
        os.replace(old, path)  # put the previous result back
        raise
    shutil.rmtree(old, ignore_errors=True)


def sha256_of(path: str | os.PathLike) -> str:
    """The sha256 (hex) of a file, read a MiB at a time."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@contextlib.contextmanager
def exclusive_lock(fh) -> Iterator[None]:
    """Hold an advisory exclusive lock on the open file ``fh`` (one process at a time; others
    wait). Where the platform has no ``fcntl`` nothing is locked: callers must tolerate repeats."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - no advisory locks on this platform
        yield
        return
    fcntl.flock(fh, fcntl.LOCK_EX)
    try:
        yield
    finally:
        fcntl.flock(fh, fcntl.LOCK_UN)
