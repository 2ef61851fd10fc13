"""The ``mono3r`` command line."""

from __future__ import annotations

import argparse
import sys


def _cmd_info(args) -> int:
    from .checkpoints import inspect_checkpoint

    info = inspect_checkpoint(args.checkpoint)
    print(f"file:             {args.checkpoint}")
    print(f"format:           {info.format}")
    print(f"model:            {info.kind}")
    print(f"architecture:     {info.architecture}")
    print(f"parameters:       {info.num_parameters:,}")
    for k, v in info.details.items():
        print(f"{k + ':':<18}{v}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mono3r", description="Mono3R: monocular cues for geometric 3D reconstruction")
    sub = p.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="describe a checkpoint (DUSt3R .pth / HF folder, MoGe model.pt, ours)")
    info.add_argument("checkpoint")
    info.set_defaults(func=_cmd_info)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as e:
        # Our loaders raise ValueError subclasses whose message names the file and the problem.
        print(f"mono3r {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
