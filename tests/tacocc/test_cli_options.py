"""The command lines' shared options: one meaning of --quiet/--progress, --preset from the presets."""

from __future__ import annotations

import argparse

import pytest

from tacocc.cli_options import add_output_options, add_preset_option, formatter, image_size, output_mode


def _parser(**preset) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="t", formatter_class=formatter())
    add_preset_option(p, **preset)
    add_output_options(p)
    return p


def test_quiet_and_progress_mean_the_same_everywhere(monkeypatch):
    p = _parser()
    assert output_mode(p.parse_args(["--quiet"])) == (False, False)
    assert output_mode(p.parse_args(["--quiet", "--progress"])) == (False, False)  # quiet wins
    assert output_mode(p.parse_args(["--progress"])) == (True, True)
    assert output_mode(p.parse_args(["--no-progress"])) == (False, True)
    monkeypatch.setattr("sys.stderr.isatty", lambda: False)
    assert output_mode(p.parse_args([])) == (False, True)  # a log file: no bars by default
    monkeypatch.setattr("sys.stderr.isatty", lambda: True)
    assert output_mode(p.parse_args([])) == (True, True)


def test_preset_option_takes_the_presets_and_the_older_name(capsys):
    p = _parser(choices=("kitti", "kitti-paper"), default="kitti")
    assert p.parse_args([]).preset == "kitti"
    assert p.parse_args(["--config", "kitti-paper"]).preset == "kitti-paper"
    for bad, says in (
        ("tiny", "this command takes kitti, kitti-paper"),
        ("kitti/fix_k", "without an ablation"),
        ("huge", "unknown preset 'huge'"),
    ):
        with pytest.raises(SystemExit):
            p.parse_args(["--preset", bad])
        assert says in capsys.readouterr().err
    assert _parser(allow_ablation=True).parse_args(["--preset", "tiny/fix_k"]).preset == "tiny/fix_k"
    assert "--config" not in _parser().format_help()  # the older name works but is not listed


def test_image_size_is_written_width_first_and_read_as_height_width():
    assert image_size("1600x900") == (900, 1600)
    with pytest.raises(argparse.ArgumentTypeError, match="WIDTHxHEIGHT"):
        image_size("1600")
