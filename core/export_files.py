"""The FE model's files: one writer per format, and the three written together.

The batch writes them in a worker process while Blender finishes the preview and
saves the .blend.
"""

from pathlib import Path

from .errors import SinewError
from .export_calculix import write_inp
from .export_febio import write_feb
from .export_vtu import write_vtu
from .fe_model import ExportResult, FEModel, writing_files

WRITERS = {"feb": write_feb, "inp": write_inp, "vtu": write_vtu}


def write_file(model: FEModel, path: Path | str, fmt: str, inp_flavour: str) -> ExportResult:
    """Write ``model`` as ``fmt`` (a key of WRITERS) to ``path``; the ``.inp`` in ``inp_flavour``."""
    if fmt not in WRITERS:
        raise SinewError(f"unknown export format {fmt!r} (one of {', '.join(WRITERS)})", stage="export")
    if fmt == "inp":
        return write_inp(path, model, flavour=inp_flavour)
    return WRITERS[fmt](path, model)


def write_files(model: FEModel, paths: dict[str, str], inp_flavour: str) -> dict[str, ExportResult | str]:
    """Each format of ``paths`` (format -> path) written; its ExportResult, or the one-line error
    of a file that failed (the others are still written: a failure leaves no partial file, as
    the writers write through ``atomic_write``)."""
    written: dict[str, ExportResult | str] = {}
    with writing_files():  # the three files share the model's checks and summaries
        for fmt, path in paths.items():
            try:
                written[fmt] = write_file(model, path, fmt, inp_flavour)
            except SinewError as err:
                written[fmt] = str(err)
            except OSError as err:  # a full disk, a folder in the way: this file fails, the others go on
                written[fmt] = str(SinewError(f"could not write {path}: {err.strerror or err}", stage="export"))
    return written
