import runpy
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_dam_break_example_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(
        sys,
        "argv",
        ["dam_break.py", "--particles", "4x5", "--steps", "20", "--frame-every", "10", "--out", str(tmp_path)],
    )
    runpy.run_path(str(EXAMPLES / "dam_break.py"), run_name="__main__")
    assert "step 20: max speed" in capsys.readouterr().out
