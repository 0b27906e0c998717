"""`python -m tacocc_prep.synth.<layout>.summary DIR`: each layout's summary reads its own layout only."""

import sys

from tacocc_prep.synth.nuscenes import summary as nuscenes_summary
from tacocc_prep.synth.semantickitti import summary as kitti_summary


def test_the_nuscenes_summary_points_a_semantickitti_folder_to_its_own_summary(tmp_path, monkeypatch, capsys):
    (tmp_path / "semantickitti_synth.json").write_text("{}")
    monkeypatch.setattr(sys, "argv", ["summary", str(tmp_path)])
    assert nuscenes_summary.main() == 1
    err = capsys.readouterr().err
    assert f"python -m tacocc_prep.synth.semantickitti.summary {tmp_path}" in err


def test_a_folder_with_no_world_is_an_error_line_naming_the_missing_file(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["summary", str(tmp_path)])
    assert kitti_summary.main() == 1
    err = capsys.readouterr().err
    assert str(tmp_path / "semantickitti_synth.json") in err and err.startswith("error: ")
    assert nuscenes_summary.main() == 1
    assert str(tmp_path / "synth_config.json") in capsys.readouterr().err


def test_a_missing_argument_prints_the_module_to_run(monkeypatch, capsys):
    for module, name in ((nuscenes_summary, "nuscenes"), (kitti_summary, "semantickitti")):
        monkeypatch.setattr(sys, "argv", ["summary"])
        assert module.main() == 2
        assert f"python -m tacocc_prep.synth.{name}.summary DIR" in capsys.readouterr().err
