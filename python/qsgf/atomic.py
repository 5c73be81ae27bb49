"""Files written so that a crash never leaves a half-written one (everything is written to a
temporary name in the target's folder and renamed over the target when complete), one writer
per output at a time (`exclusive`), and checkpoints read without running anything they
contain."""

from __future__ import annotations

import fcntl
import glob
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[str]:
    """Yields a temporary path to write; renames it to `path` if the block succeeds, removes
    it otherwise. `suffix` matters to writers that choose the format by extension. Temporary
    files of `path` left by a killed writer are removed first. A link at `path` is refused, never
    replaced or written through (the commands refuse it before their work; this is the last guard)."""
    path = Path(path)
    if path.is_symlink():
        raise FileExistsError(f"{path} is a link; qsgf writes no output over or through a link: give another path")
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_orphans(path, suffix)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f"{path.name}.{os.getpid()}.", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; the file gets what the umask allows, as open() would
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def check_writable_folder(folder: str | os.PathLike, what: str) -> None:
    """Refuses, in one line naming `what` (the output's flag) and the folder, an output folder
    that cannot be written (made first where missing), before any work for the output is done."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tempfile.NamedTemporaryFile(dir=folder, prefix=".qsgf-write-test-").close()
    except OSError as err:
        raise PermissionError(f"{what}: cannot write to {folder}: {err}") from err


def _remove_orphans(path: Path, suffix: str) -> None:
    """Removes the temporary files of `path` that a killed writer left (their names carry the
    writer's pid, and no process of that pid is running)."""
    for tmp in path.parent.glob(f"{glob.escape(path.name)}.*{suffix}"):
        pid = tmp.name[len(path.name) + 1 :].split(".", 1)[0]
        if pid.isdigit() and not _running(int(pid)):
            tmp.unlink(missing_ok=True)


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        pass
    return True


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def exclusive(path: str | os.PathLike, what: str, folder: bool = False) -> Iterator[None]:
    """Holds a lock on the output `path` (a file, or with `folder` a run folder, created if
    needed) while the block runs, so that a second process writing the same output is refused
    with a one-line error naming `what` and the first writer's pid, instead of both writing and
    mixing their results. Folders it had to create are removed again if the block left them
    empty."""
    path = Path(path)
    lock = path / ".lock" if folder else path.with_name(path.name + ".lock")
    made = [p for p in (lock.parent, *lock.parent.parents) if not p.exists()]  # removed again if left empty
    lock.parent.mkdir(parents=True, exist_ok=True)
    try:  # a link at the lock's name is never followed: the file it names is the user's
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except OSError as err:
        if not lock.is_symlink():
            raise
        raise FileExistsError(f"{what}: {lock} is a link (to {os.readlink(lock)}), not qsgf's lock file: remove it") from err
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        other = os.read(fd, 32).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise FileExistsError(
            f"{what}: {path} is being written by another process (pid {other}); wait for it to end or choose another output"
        ) from None
    try:
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        yield
    finally:
        if lock.exists():
            lock.unlink()
        os.close(fd)
        for folder_made in made:  # innermost first: a run that failed before writing leaves no empty folders
            try:
                folder_made.rmdir()
            except OSError:
                break


# The kinds of file qsgf writes with torch.save; each names its kind and format version in it.
PRETRAINED_MODEL = "pretrained model"  # a `qsgf pretrain` run's model.pt
PRETRAINING_CHECKPOINT = "pretraining checkpoint"  # its checkpoints/last.pt
RL_CHECKPOINT = "RL checkpoint"  # a train-rl seed's checkpoint.pt or best.pt
HSE_AUTOENCODER = "HSE autoencoder"  # `qsgf semantics`' 512 -> 3 autoencoder
ENCODED_DATASET = "encoded-dataset cache"  # train-rl's encoder-inputs.pt
FORMAT_VERSION = 1


def atomic_save(obj: dict, path: str | os.PathLike, kind: str) -> Path:
    """torch.save of `obj` with its `kind` (one of the kinds above) and format version, atomically."""
    import torch

    with atomic_path(path) as tmp:
        torch.save({**obj, "kind": kind, "format_version": FORMAT_VERSION}, tmp)
    return Path(path)


def kind_of(state: dict) -> str:
    """The kind a loaded file says it is; for a file written before kinds were recorded, the
    kind its keys show."""
    if "kind" in state:
        return str(state["kind"])
    keys = set(state)
    if {"model", "optimizer", "step"} <= keys:
        return PRETRAINING_CHECKPOINT
    if {"model", "config"} <= keys:
        return PRETRAINED_MODEL
    if "agent" in keys:
        return RL_CHECKPOINT
    if {"state_dict", "config"} <= keys:
        return HSE_AUTOENCODER
    if {"key", "episodes"} <= keys:
        return ENCODED_DATASET
    return "file of no kind qsgf writes"


def load_checkpoint(path: str | os.PathLike, what: str = "checkpoint", kinds: tuple[str, ...] = ()) -> dict:
    """torch.load restricted to tensors and plain Python values (`weights_only`): a file from
    someone else cannot run code when loaded. Every checkpoint qsgf writes is of that kind; a
    file that is not gets a one-line error naming `what` and the path, as does a file of
    another kind than `kinds` (any kind when empty), naming the kind it is. A file changed since
    it was written (a flipped bit, a partial overwrite) is refused by the CRC-32 that the zip
    archive torch.save writes records of every member, which torch.load does not check."""
    import pickle
    import zipfile

    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what}: no file at {path}")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive
        raise ValueError(f"{what}: {path} is not a checkpoint: not a torch file (truncated, or another kind of file)")
    try:
        with zipfile.ZipFile(path) as archive:
            damaged = archive.testzip()  # the first member whose bytes fail their CRC-32
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise ValueError(f"{what}: {path} is not a checkpoint: an unreadable torch archive ({type(e).__name__})") from None
    if damaged is not None:
        raise ValueError(
            f"{what}: {path} is damaged: its {damaged.split('/', 1)[-1]} fails the CRC-32 check the archive records "
            "(the file changed after it was written); restore a copy or make it again"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, AttributeError) as e:
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(
            f"{what}: {path} is not a checkpoint of tensors and plain values that qsgf can load safely ({reason[:160]})"
        ) from None
    if not isinstance(state, dict):
        raise ValueError(f"{what}: {path} holds a {type(state).__name__}, not a qsgf checkpoint")
    if kinds and kind_of(state) not in kinds:
        raise ValueError(f"{what}: {path} is a {kind_of(state)}, not a {' or a '.join(kinds)}")
    if state.get("format_version", FORMAT_VERSION) > FORMAT_VERSION:
        raise ValueError(f"{what}: {path} was written by a newer qsgf (format {state['format_version']}); upgrade qsgf to read it")
    return state


# The kinds of HDF5 file qsgf writes (`file_kind`).
QSGF_DATASET = "qsgf dataset"  # collect's, import-robomimic's and rerender's (qsgf.data.dataset)
HSE_MAPS = "maps file of qsgf semantics"  # the HSE maps of a dataset
NO_KIND = "file of no kind qsgf writes"


def file_kind(path: str | os.PathLike) -> str:
    """What the existing file `path` holds, for a refusal to replace it: the kind of a torch
    file qsgf writes (`kind_of`), a qsgf dataset (its HDF5 `format` attribute), HSE maps
    (their `settings` attribute beside an episodes group), or NO_KIND."""
    import zipfile

    import h5py

    from qsgf.data.dataset import FORMAT

    if zipfile.is_zipfile(path):
        try:
            return kind_of(load_checkpoint(path))
        except (OSError, ValueError):
            return NO_KIND
    try:
        if not h5py.is_hdf5(path):
            return NO_KIND
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") == FORMAT:
                return QSGF_DATASET
            if "settings" in f.attrs and isinstance(f.get("episodes"), h5py.Group):
                return HSE_MAPS
    except OSError:
        pass
    return NO_KIND


def sha256_of(path: str | os.PathLike) -> str:
    """The file's SHA-256, hex."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_pinned_weights(path: str | os.PathLike, sha256: str, what: str) -> dict:
    """A weight file that an installed package ships in torch's legacy (non-zip) format, which
    torch >= 2.16 no longer reads under `weights_only`: loaded in full only when its SHA-256 is
    `sha256`, the one recorded in qsgf's source for that package's file, so that no other file
    can run code when loaded. A file that differs gets one line naming it."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what}: no file at {path} (reinstall the package that ships it)")
    found = sha256_of(path)
    if found != sha256:
        raise ValueError(
            f"{what}: {path} has SHA-256 {found[:16]}..., not the {sha256[:16]}... of the file qsgf was tested with: "
            "reinstall the package that ships it"
        )
    return torch.load(path, map_location="cpu", weights_only=False)  # the pinned file: tensors in an OrderedDict


WRITER = "qsgf"  # how the PNG and JSON files qsgf writes beside a user's file name their writer


def read_json(path: str | os.PathLike, what: str) -> dict:
    """The JSON object in `path`, a file qsgf wrote (a run's config.json, a seed's final.json or
    inputs.json, a collection's meta.json); a one-line ValueError naming the file and `what` it
    is when it is not valid JSON or not an object (edited or damaged by hand)."""
    import json

    path = Path(path)
    try:
        value = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{what}: {path} is not valid JSON ({err.msg} at line {err.lineno}): the file is damaged") from None
    except UnicodeDecodeError:
        raise ValueError(f"{what}: {path} is not a text file: the file is damaged") from None
    if not isinstance(value, dict):
        raise ValueError(f"{what}: {path} holds a JSON {type(value).__name__}, not an object: the file is damaged")
    return value


def check_no_links(folder: str | os.PathLike, what: str) -> None:
    """Refuses, in one line naming `what` (its key or flag), an output folder that is, or
    holds anywhere inside it, a symbolic link: a command writes its outputs there itself,
    never through a link into someone else's files."""
    folder = Path(folder)
    if folder.is_symlink():
        raise FileExistsError(f"{what}: {folder} is a link (to {os.readlink(folder)}); give the folder itself")
    if not folder.is_dir():
        return
    for root, dirs, files in os.walk(folder):
        for name in (*dirs, *files):
            entry = Path(root) / name
            if entry.is_symlink():
                raise FileExistsError(
                    f"{what}: {entry} is a link (to {os.readlink(entry)}); qsgf writes inside {folder} itself, never through a link: "
                    "replace it by what it names"
                )


def check_not_an_input(out: str | os.PathLike, inputs: dict[str, str | os.PathLike], what: str) -> Path:
    """`out`, refused in one line naming `what` (its flag) when it is one of the files the command
    reads (`inputs`: name -> path; the same file by any path, a link or a hard link included),
    so that no output replaces its own input."""
    out = Path(out)
    if out.exists():
        for name, path in inputs.items():
            if path and Path(path).exists() and os.path.samefile(out, path):
                raise ValueError(f"{what}: {out} is the {name} this command reads; give another output")
    return out


def check_sibling(path: str | os.PathLike, what: str) -> Path:
    """`path`, a file a command writes beside one the user named (a dataset's contact sheet, a
    checkpoint's probe result) without being given its name: refused, in one line, when a file
    there was not written by qsgf (a PNG's "Software" text, a JSON's "written_by"), so that no
    command replaces a file the user made; a link is never written through."""
    import json

    path = Path(path)
    if path.is_symlink():
        raise FileExistsError(f"{what}: {path} is a link; give the output's name")
    if not path.exists():
        return path
    mark = None
    try:
        if path.suffix == ".png":
            from PIL import Image

            with Image.open(path) as image:
                mark = image.info.get("Software")
        elif path.suffix == ".json":
            mark = json.loads(path.read_text()).get("written_by")
    except (OSError, ValueError, AttributeError):
        mark = None
    if mark != WRITER:
        raise FileExistsError(f"{what}: {path} exists and was not written by qsgf; give the output's name, or move that file")
    return path
