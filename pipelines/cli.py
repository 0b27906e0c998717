"""`tacocc-prep`: offline prep. `synth` writes a synthetic world in the nuScenes (or SemanticKITTI) layout;
`nuscenes` builds the Parquet cache from a nuScenes dataroot and SurroundOcc labels; `semantickitti` from a
SemanticKITTI SSC root; `merge` writes the manifest; `labels` makes SurroundOcc-format occupancy labels from a
nuScenes dataroot with nuScenes-lidarseg."""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional

from tacocc.cli_options import formatter


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tacocc-prep", description=__doc__, formatter_class=formatter())
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    from . import prep_cli
    from .labels import cli as labels_cli
    from .synth import cli as synth_cli

    synth_cli.add_parser(sub)
    prep_cli.add_parsers(sub)
    labels_cli.add_parser(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.run(args, parser) or 0)


if __name__ == "__main__":
    sys.exit(main())
