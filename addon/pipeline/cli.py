"""The command line: ``blender -b --command sinew run ...`` (and ``./sinew run``, same function).

Registered with ``bpy.utils.register_cli_command``; the launcher calls :func:`main` directly
when it runs inside the ``bpy`` module, so both take the same path.
"""

import argparse
import contextlib
import os
import sys
import traceback
from pathlib import Path

from ...core import parameters as core_parameters
from ...core.dataset import output_names
from ...core.errors import (
    EXIT_BAD_INPUT,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_OUTPUT_CLOSED,
    SinewError,
    one_line,
)
from ...core.output_folder import ERROR_LOG


class _Parser(argparse.ArgumentParser):
    """argparse whose bad-invocation message is one line (and exit code 2)."""

    def error(self, message):
        raise SinewError(f"{message} (see sinew run --help)")


def _positive(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{one_line(repr(text), 40)} is not a whole number")
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is less than 1")
    return value


def _parser():
    from .batch import PIPELINE

    parser = _Parser(prog="sinew", description="Sinew batch pipeline")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the pipeline on a dataset manifest (or 'phantom')")
    run.add_argument(
        "sources",
        nargs="*",
        metavar="SOURCE",
        help="sinew-dataset/1 manifests (.json), label maps (.nii, .nii.gz with a label table "
        "beside it, .seg.nrrd, or a folder of one-structure .nii.gz), .blend files whose objects "
        "carry roles, or "
        "'phantom'; none: the .blend Blender has open. Several sources (a cohort) run as "
        "separate processes, each into OUT/<source name>/",
    )
    run.add_argument("--out", required=True, help="output folder")
    run.add_argument(
        "--jobs", type=_positive, default=1, help="with several sources: how many run at the same time (default 1)"
    )
    run.add_argument(
        "--task-index",
        type=_positive,
        metavar="K",
        help="with several sources: run only the K-th (1-based) into OUT/<name>/, as one "
        "task of a cluster job array (e.g. --task-index $SLURM_ARRAY_TASK_ID)",
    )
    run.add_argument("--stages", help=f"comma-separated stages to run, of {','.join(PIPELINE)} (default: all)")
    run.add_argument("--params", help="TOML file of parameters (see core/parameters.py)")
    run.add_argument("--force", action="store_true", help="overwrite a non-empty output folder")
    run.add_argument(
        "--workers",
        type=_positive,
        default=None,
        help="worker processes for the per-object stages: smoothing, tendons, "
        "self-intersections, overlaps, tet meshing (default and most: one per core and per object)",
    )
    report = sub.add_parser(
        "cohort-report",
        help="gather a cohort's DIR/<subject>/report.json into "
        "DIR/cohort.csv and DIR/cohort.png (time, tets, failures per subject)",
    )
    report.add_argument("folder", metavar="DIR", help="the cohort's output folder (run --out)")
    return parser


# a child process of the bpy module running an installed extension's command line
_CHILD_BOOT = """
import importlib, sys
import bpy
module = sys.argv[1]
if module not in bpy.context.preferences.addons:
    bpy.ops.preferences.addon_enable(module=module)
sys.exit(importlib.import_module(module + ".addon.pipeline.cli").main(sys.argv[2:]))
"""


def _child_command(source, out, options):
    """The command that runs one source of a cohort in its own process."""
    import bpy

    args = ["run", source, "--out", out, *options]
    if bpy.app.binary_path:  # a real Blender
        return [bpy.app.binary_path, "-b", "--command", "sinew", *args]
    package = __package__.rsplit(".", 2)[0]
    if package.startswith("bl_ext."):  # installed extension in the bpy module
        return [sys.executable, "-c", _CHILD_BOOT, package, *args]
    runner = Path(__file__).resolve().parents[2] / "tools" / "run_in_bpy.py"  # the bpy module, from a checkout
    return [sys.executable, str(runner), *args]


def cohort_folders(sources):
    """The folder of each source of a cohort under OUT: its file name made a safe file name."""
    stems = [Path(s).stem for s in sources]
    if len(set(stems)) != len(stems):
        raise SinewError("cohort sources need distinct file names (each gets OUT/<name>/)", stage="cohort")
    folders = output_names(stems)
    return [folders[stem] for stem in stems]


def run_cohort(args, options):
    """Each source in its own process, ``--jobs`` at a time; returns the worst exit code.

    On a cluster, run the same command once per source instead (e.g. a job array indexing a list
    of manifests); each run is independent and writes only its own folder."""
    import subprocess
    from concurrent.futures import ThreadPoolExecutor

    names = cohort_folders(args.sources)

    def one(source, name):
        out = str(Path(args.out) / name)
        code = subprocess.run(_child_command(source, out, options)).returncode
        print(one_line(f"[sinew] cohort: {name} finished with exit code {code}"), flush=True)
        return code

    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        codes = list(pool.map(one, args.sources, names))
    return max(codes)


def main(argv):
    """Entry point; returns the process exit code: 0 all ok, 1 some objects failed, 2 bad invocation
    or input (nothing written), 3 internal error (traceback in OUT/sinew-error.log), 130 Ctrl-C,
    141 the output was closed (``| head`` ended, a pager was quit): stopped as Ctrl-C stops."""
    args = None
    try:
        args = _parser().parse_args(argv)
        return _run(args)
    except SystemExit as stop:  # --help
        return int(stop.code or 0) if isinstance(stop.code, int) or stop.code is None else EXIT_BAD_INPUT
    except SinewError as err:
        print(f"[sinew] error: {err}", file=sys.stderr, flush=True)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"[sinew] interrupted{_left_as_it_was(args)}", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # whoever read the lines went away: not a bug, the run stops as on Ctrl-C
        # the interpreter's last flush of the dead pipe would raise again on the way out
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        with contextlib.suppress(OSError):
            print(f"[sinew] stopped: the output was closed{_left_as_it_was(args)}", file=sys.stderr, flush=True)
        return EXIT_OUTPUT_CLOSED
    except Exception as err:  # noqa: BLE001  (a bug: one line here, the traceback in the output folder)
        print(
            f"[sinew] internal error: {one_line(f'{type(err).__name__}: {err}', 300)}{_write_error_log(args)}",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_INTERNAL


def _left_as_it_was(args):
    return one_line(f"; {args.out} was left as it was") if getattr(args, "out", None) else ""


def _write_error_log(args):
    """Write the traceback into ``OUT/sinew-error.log``; returns where it went, for the message."""
    text = traceback.format_exc()
    try:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / ERROR_LOG).write_text(text)
        return one_line(f"; traceback in {out / ERROR_LOG} (please report it)")
    except (OSError, AttributeError, TypeError):
        return " (the traceback could not be written: " + one_line(text.strip().splitlines()[-1], 200) + ")"


def _cohort_report(folder):
    from ...core.cohort import cohort_report

    result = cohort_report(folder)
    failed = result.failed_subjects
    print(
        one_line(
            f"[sinew] cohort: {len(result.rows)} subjects, {len(failed)} with failures"
            f"{': ' + ', '.join(failed) if failed else ''}; wrote {result.csv_path} and "
            f"{result.plot_path}"
        ),
        flush=True,
    )
    return 0


def _run(args):
    if args.command == "cohort-report":
        return _cohort_report(args.folder)
    from . import batch

    if args.task_index is not None:
        if not 1 <= args.task_index <= len(args.sources):
            raise SinewError(
                f"--task-index {args.task_index} is outside 1..{len(args.sources)} (the number of sources)",
                stage="cohort",
            )
        source = args.sources[args.task_index - 1]
        args.out = str(Path(args.out) / cohort_folders(args.sources)[args.task_index - 1])
        args.sources = [source]
    stages = [s.strip() for s in args.stages.split(",")] if args.stages is not None else None
    batch.check_stages(stages)  # a typo is refused before anything is read or written
    params = core_parameters.load_toml(args.params) if args.params else None
    if len(args.sources) > 1:
        options = [o for o in ("--force",) if args.force]
        options += [
            x
            for k in ("stages", "params", "workers")
            if getattr(args, k) is not None
            for x in (f"--{k}", str(getattr(args, k)))
        ]
        return run_cohort(args, options)
    source = args.sources[0] if args.sources else None
    _, code = batch.run_batch(
        source, args.out, stage_names=stages, params=params, force=args.force, workers=args.workers
    )
    return code
