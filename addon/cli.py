"""The command line: ``blender -b --command sinew run ...`` (and ``./sinew run``, same function).

Registered with ``bpy.utils.register_cli_command``; the launcher calls :func:`main` directly
when it runs inside the ``bpy`` module, so both take the same path.
"""
import argparse
import os
import sys

from ..core import parameters as core_parameters
from ..core.errors import SinewError


def _parser():
    parser = argparse.ArgumentParser(prog="sinew", description="Sinew batch pipeline")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the pipeline on a dataset manifest (or 'phantom')")
    run.add_argument("source", nargs="?", help="a sinew-dataset/1 manifest (.json), a .blend whose objects "
                     "carry roles, or 'phantom'; omitted: the .blend Blender has open")
    run.add_argument("--out", required=True, help="output folder")
    run.add_argument("--stages", help="comma-separated stages to run (default: all)")
    run.add_argument("--params", help="TOML file of parameters (see core/parameters.py)")
    run.add_argument("--force", action="store_true", help="overwrite a non-empty output folder")
    run.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                     help="worker processes for tet meshing (default: one per core)")
    return parser


def main(argv):
    """Entry point; returns the process exit code."""
    from . import batch
    try:
        args = _parser().parse_args(argv)
    except SystemExit as stop:  # argparse exits on --help or bad arguments
        return int(stop.code or 0)
    try:
        params = core_parameters.load_toml(args.params) if args.params else None
        stages = [s.strip() for s in args.stages.split(",")] if args.stages else None
        _, code = batch.run_batch(args.source, args.out, stage_names=stages, params=params, force=args.force,
                                       workers=args.workers)
    except SinewError as err:
        print(f"[sinew] error: {err}", file=sys.stderr)
        return 2
    return code
