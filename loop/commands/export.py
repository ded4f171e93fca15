"""``gripforge export RUN_DIR --format stl|3mf|step|vti [--full] [--out DIR]``.

Writes printable geometry of a run folder's design (see :mod:`loop.export`):
the cuboid cover report is printed, one line per material.
"""

from __future__ import annotations

import argparse

from loop.export import FORMATS, export_run


def cmd_export(args: argparse.Namespace) -> int:
    """Export a run folder; prints the cover report and the files written."""
    formats = [f.strip() for item in (args.format or ["stl"]) for f in item.split(",") if f.strip()]
    report = export_run(args.run_dir, formats, out_dir=args.out, full=args.full, threshold=args.threshold,
                        seed=args.seed)
    print("\n".join(report.lines()))
    return 0 if all(m.exact for m in report.materials) else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``export`` sub-command."""
    p = subparsers.add_parser(
        "export", help="printable geometry of a run folder (STL per material, 3MF, STEP, VTI)",
        description="Threshold a run folder's design per material, cover it with cuboids and write meshes. "
                    "The default is the optimised (half) domain; --full mirrors it at x = 0 into the gripper. "
                    "STL and 3MF meshes are watertight and 2-manifold with the voxels' exact volume: voxels "
                    "that touch only along an edge or at a corner are taken apart there by 1e-3 of a voxel.")
    p.add_argument("run_dir", help="run folder with config.json and design.npz")
    p.add_argument("--format", action="append", metavar="FMT",
                   help=f"one of {', '.join(FORMATS)}; repeat or separate by commas (default stl)")
    p.add_argument("--full", action="store_true",
                   help="mirror the half model at its symmetry plane x = 0 (the full gripper, twice the volume)")
    p.add_argument("--out", help="output folder (default RUN_DIR/export)")
    p.add_argument("--threshold", type=float, default=0.5, help="density threshold per material (default 0.5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the cuboid cover's seed-voxel order (default 0)")
    p.set_defaults(func=cmd_export)
