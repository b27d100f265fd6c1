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


def test_vorticity_comparison_example_writes_its_outputs(tmp_path, monkeypatch, capsys):
    import json

    monkeypatch.setattr(
        sys,
        "argv",
        ["vorticity_comparison.py", "--particles", "6x8", "--steps", "20", "--frame-every", "10"]
        + ["--out", str(tmp_path)],
    )
    runpy.run_path(str(EXAMPLES / "vorticity_comparison.py"), run_name="__main__")
    assert "ratio with/without" in capsys.readouterr().out
    summary = json.loads((tmp_path / "comparison.json").read_text())
    curves = summary["curves"]
    assert set(curves) == {"PCISPH", "PCISPH + multi-level vorticity"}
    assert all(len(c["enstrophy"]) == 2 and c["enstrophy"][-1] > 0 for c in curves.values())
    from PIL import Image

    w, h = Image.open(tmp_path / "comparison.png").size
    assert w == 2 * 640 and h > 100
    for run in ("pcisph", "multilevel"):
        assert len(list((tmp_path / run / "frames").glob("frame_*.ply"))) == 2
        assert (tmp_path / run / "renders" / "animation.gif").is_file()
        assert list((tmp_path / run / "tensorboard").glob("events.*"))


def test_taylor_green_example_reports_the_decay(tmp_path, monkeypatch, capsys):
    import json

    argv = ["taylor_green.py", "--particles", "16", "--steps", "10", "--report-every", "5", "--out", str(tmp_path)]
    monkeypatch.setattr(sys, "argv", argv)
    try:
        runpy.run_path(str(EXAMPLES / "taylor_green.py"), run_name="__main__")
    except SystemExit as exit_:
        assert exit_.code == 0
    assert "E/E_analytic" in capsys.readouterr().out
    rows = json.loads((tmp_path / "report.json").read_text())["rows"]
    assert [r["step"] for r in rows] == [5, 10] and not rows[-1]["diverged"]
    assert abs(rows[-1]["mode_amplitude_over_analytic"] - 1) < 0.05


def test_learn_viscosity_example_recovers_the_viscosity_through_the_simulator(tmp_path, monkeypatch, capsys):
    # Gradients of a 10-step rollout with respect to nu drive Adam from 0.002 to the true 0.01.
    argv = ["learn_viscosity.py", "--particles", "12", "--rollout", "10", "--iterations", "40"]
    monkeypatch.setattr(sys, "argv", argv + ["--tensorboard", str(tmp_path)])
    try:
        runpy.run_path(str(EXAMPLES / "learn_viscosity.py"), run_name="__main__")
    except SystemExit as exit_:
        assert exit_.code == 0
    out = capsys.readouterr().out
    nu = float(out.split("recovered nu = ")[1].split()[0])
    assert abs(nu / 0.01 - 1) < 0.01, out[-400:]
    assert list(tmp_path.glob("events.*"))
