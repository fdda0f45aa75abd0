"""The output folder of a batch run: written all at once, or marked incomplete.

A run writes into a temporary folder next to ``--out`` (same parent, so the final move is a
rename on one file system). At the end it is renamed to ``--out``; when ``--out`` already
exists (``--force``), an ``INCOMPLETE`` marker is written first, the old outputs the previous run
listed in its ``report.json`` (``"outputs"``: only those, never other files) are removed, the new
files moved in (``report.json`` last) and the marker removed. A run killed on the way leaves
either its temporary folder (removed and named by the next run) or the marker (named, and
cleared by ``--force``). Nothing is ever written outside ``--out`` and that temporary folder.
"""

import json
import os
import shutil
import tempfile
from pathlib import Path

from .errors import SinewError

MARKER = "INCOMPLETE"
ERROR_LOG = "sinew-error.log"
REPORT = "report.json"
_STAGING = ".sinew-partial-"
_STAGE = "output"


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _staging_pid(folder):
    try:
        return int(folder.name.rsplit(_STAGING, 1)[1].split("-", 1)[0])
    except (IndexError, ValueError):
        return None


def _is_within(path, folder):
    try:
        return path.resolve().is_relative_to(folder.resolve())
    except (OSError, RuntimeError):
        return False


class OutputFolder:
    """``--out`` of one run: :meth:`check` (writes nothing), :meth:`start` (the temporary
    folder to write into), :meth:`publish` (move it into place), :meth:`discard`."""

    def __init__(self, out, *, force=False, inputs=()):
        self.out = Path(os.path.abspath(out))  # "." or "a/.." name a folder with a parent too
        self.force = force
        self.inputs = [Path(p) for p in inputs]
        self.staging = None
        self.notes = []  # one-line notes for the log (an interrupted run found, ...)

    # --- before anything is written ------------------------------------------------------------

    def check(self) -> None:
        """Refuse, with one line, an output folder this run must not write: nothing is created."""
        out = self.out
        if out.is_symlink() and not out.exists():
            raise SinewError(f"--out {out} is a broken symbolic link", stage=_STAGE)
        if out.exists() and not out.is_dir():
            raise SinewError(f"--out {out} is an existing file, not a folder", stage=_STAGE)
        inside = [p for p in self.inputs if _is_within(p, out)]
        if inside:  # even with --force: a run never overwrites what it reads
            raise SinewError(
                f"output folder {out} holds input files of this run ({inside[0].name}); choose another folder",
                stage=_STAGE,
            )
        for folder in self._stagings():
            pid = _staging_pid(folder)
            if pid is not None and pid != os.getpid() and _alive(pid):
                raise SinewError(
                    f"another Sinew run (pid {pid}) is writing {out}; wait for it or choose another folder",
                    stage=_STAGE,
                )
        marker = out / MARKER
        if marker.exists() and not self.force:
            raise SinewError(
                f"output folder {out} holds an interrupted run ({self._marker_text()}): its "
                "outputs are partial; use --force to replace them",
                stage=_STAGE,
            )
        if out.is_dir() and not self.force and self._foreign_or_old(out):
            raise SinewError(f"output folder {out} exists and is not empty (use --force to overwrite)", stage=_STAGE)
        for parent in out.parents:  # the first one that exists must be a folder
            if parent.exists():
                if not parent.is_dir():
                    raise SinewError(f"--out {out}: {parent} is a file, not a folder", stage=_STAGE)
                break

    def _marker_text(self):
        try:
            info = json.loads((self.out / MARKER).read_text())
            return f"marker {MARKER} left by pid {info.get('pid')}"
        except (OSError, ValueError, AttributeError):
            return f"marker {MARKER}"

    def _foreign_or_old(self, out):
        return any(p.name not in (ERROR_LOG,) for p in out.iterdir())

    def _stagings(self):
        parent = self.out.parent
        try:
            return sorted(parent.glob(f".{self.out.name}{_STAGING}*")) if parent.is_dir() else []
        except OSError:
            return []

    # --- writing ------------------------------------------------------------------------------

    def start(self) -> Path:
        """Create and return the temporary folder to write into (next to ``--out``)."""
        for folder in self._stagings():  # check() found their runs dead
            pid = _staging_pid(folder)
            if pid is None or pid == os.getpid() or not _alive(pid):
                shutil.rmtree(folder, ignore_errors=True)
                self.notes.append(
                    f"an earlier run into {self.out} was interrupted (pid {pid}); removed its "
                    f"temporary folder {folder.name}"
                )
        try:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self.staging = Path(
                tempfile.mkdtemp(prefix=f".{self.out.name}{_STAGING}{os.getpid()}-", dir=self.out.parent)
            )
            umask = os.umask(0)
            os.umask(umask)
            self.staging.chmod(0o777 & ~umask)  # it becomes --out: a folder like mkdir makes
            if self.out.is_dir():  # the files are moved in at the end: it must take them
                probe = self.out / f".sinew-probe-{os.getpid()}"
                probe.write_bytes(b"")
                probe.unlink()
        except OSError as err:
            self.discard()
            raise SinewError(f"cannot write {self.out}: {err.strerror or err}", stage=_STAGE)
        return self.staging

    def publish(self) -> list[str]:
        """Move the written files into ``--out``; returns their paths relative to it."""
        staging, out = self.staging, self.out
        files = sorted(p.relative_to(staging).as_posix() for p in staging.rglob("*") if p.is_file())
        files.sort(key=lambda rel: rel == REPORT)  # the report last: its presence means complete
        try:
            if out.is_dir() and not any(out.iterdir()):
                out.rmdir()
            if not out.exists():
                os.rename(staging, out)
                self.staging = None
                return files
            old = self.owned()
            marker = out / MARKER
            marker.write_text(json.dumps({"pid": os.getpid(), "writing": files, "replacing": old}))
            for rel in old:
                target = out / rel
                if not target.is_symlink() and target.is_file() and _is_within(target, out):
                    target.unlink()
            for folder in {(out / rel).parent for rel in old}:
                if folder != out and folder.is_dir() and _is_within(folder, out) and not any(folder.iterdir()):
                    folder.rmdir()
            for rel in files:
                (out / rel).parent.mkdir(parents=True, exist_ok=True)
                os.replace(staging / rel, out / rel)
            marker.unlink()
        except OSError as err:
            raise SinewError(f"cannot write {out}: {err.strerror or err}", stage=_STAGE)
        self.discard()
        return files

    def owned(self) -> list[str]:
        """The files of ``--out`` an earlier run wrote (its report's ``outputs``, the files an
        interrupted move was writing), as safe relative paths."""
        out, listed = self.out, [ERROR_LOG]
        try:
            report = json.loads((out / REPORT).read_text())
            if isinstance(report, dict):
                listed += report.get("outputs") or _outputs_of_old_report(report)
        except (OSError, ValueError):
            pass
        try:
            marker = json.loads((out / MARKER).read_text())
            listed += marker.get("writing", []) + marker.get("replacing", [])
        except (OSError, ValueError, AttributeError):
            pass
        safe = []
        for rel in dict.fromkeys(r for r in listed if isinstance(r, str)):
            parts = Path(rel).parts
            if rel and not Path(rel).is_absolute() and ".." not in parts:
                safe.append(rel)
        return safe

    def discard(self) -> None:
        if self.staging is not None:
            shutil.rmtree(self.staging, ignore_errors=True)
            self.staging = None


def _outputs_of_old_report(report):
    """What a run before ``"outputs"`` existed wrote, from its dataset and object names."""
    name = report.get("dataset")
    files = [REPORT, "preview.png"]
    if isinstance(name, str):
        files += [f"{name}.{x}" for x in ("feb", "inp", "vtu", "blend")]
    objects = report.get("objects")
    if isinstance(objects, dict):
        files += [f"surfaces/{n}.ply" for n in objects if isinstance(n, str)]
    return files
