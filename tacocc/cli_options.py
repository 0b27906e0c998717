"""What every tacocc command line shares: the help formatter, the output options, the preset option and
the argument types. The flag names are listed in docs/cli.md.

Output, the same in every command:

- progress bars go to stderr; by default they show when stderr is a terminal; ``--progress`` shows them
  anyway (a log file), ``--no-progress`` never;
- results (tables, summaries, "wrote ..." lines) go to stdout;
- ``--quiet``: neither progress bars nor results; only warnings and errors, on stderr. The files a command
  writes are the same with or without it.
"""

from __future__ import annotations

import argparse
import sys
from typing import Optional, Tuple, Type

from .presets import PRESETS, preset_by_name


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default, except where there is none to show (None, False) or the help says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default in (None, False, argparse.SUPPRESS) or "default" in (action.help or ""):
            return action.help or ""
        return super()._get_help_string(action)


class RawDescriptionDefaultsHelpFormatter(argparse.RawDescriptionHelpFormatter, DefaultsHelpFormatter):
    """`DefaultsHelpFormatter` that keeps the description's line breaks (a module docstring as the help)."""


def formatter(raw_description: bool = False) -> Type[argparse.HelpFormatter]:
    """The help formatter of every command (``raw_description``: keep the description's own layout)."""
    return RawDescriptionDefaultsHelpFormatter if raw_description else DefaultsHelpFormatter


def add_output_options(p: argparse.ArgumentParser) -> None:
    """``--quiet`` and ``--progress`` / ``--no-progress`` (the module docstring says what they mean)."""
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bars on stderr (default: when stderr is a terminal)",
    )
    p.add_argument("--quiet", action="store_true", help="print only warnings and errors: no progress bars, no tables")


def output_mode(args: argparse.Namespace) -> Tuple[bool, bool]:
    """(show progress bars, print results) from `add_output_options`' flags."""
    if args.quiet:
        return False, False
    progress = args.progress if args.progress is not None else sys.stderr.isatty()
    return bool(progress), True


def _preset_name(allow_ablation: bool, choices: Optional[Tuple[str, ...]]):
    def parse(text: str) -> str:
        try:
            preset = preset_by_name(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        if "/" in text and not allow_ablation:
            raise argparse.ArgumentTypeError(f"{text!r}: this command takes a preset without an ablation")
        if choices is not None and preset.name not in choices:
            raise argparse.ArgumentTypeError(f"{text!r}: this command takes {', '.join(choices)}")
        return text

    return parse


def add_preset_option(
    p: argparse.ArgumentParser,
    default: str = "tiny",
    choices: Optional[Tuple[str, ...]] = None,
    allow_ablation: bool = False,
    help: str = "the preset (tacocc.presets)",
) -> None:
    """``--preset NAME`` from `tacocc.presets.PRESETS` (``choices``: a subset), ``NAME/ABLATION`` where
    ``allow_ablation``; ``--config``, its older name, still works and is not listed."""
    names = choices if choices is not None else tuple(PRESETS)
    metavar = "{" + ",".join(names) + "}" + ("[/ABLATION]" if allow_ablation else "")
    kind = _preset_name(allow_ablation, choices)
    p.add_argument("--preset", type=kind, default=default, metavar=metavar, help=help)
    p.add_argument("--config", dest="preset", type=kind, default=argparse.SUPPRESS, help=argparse.SUPPRESS)


def image_size(text: str) -> Tuple[int, int]:
    """``"400x225"`` (WIDTHxHEIGHT, as image tools print a size) -> (225, 400): height, width."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 400x225, got {text!r}") from None
    return h, w
