"""Ctrl-C during ``simulate`` and ``generate``: one line saying what was written and how to resume,
exit code 130, no traceback, no partial file; the resume then finishes the run."""

from pathlib import Path

import numpy as np

from torchsph.cli import EXIT_INTERRUPTED, main
from torchsph.simulator.simulator import Simulator

SMALL = ["simulate", "dam_break", "--dim", "2", "--particles", "4x4", "--frame-every", "2", "--checkpoint-every", "1",
         "--quiet", "--no-tensorboard", "--render-every", "0"]  # fmt: skip


def _interrupt_after(monkeypatch, target, name, calls: int):
    """Make ``target.name`` raise KeyboardInterrupt on its ``calls``-th call (as Ctrl-C would)."""
    original, count = getattr(target, name), [0]

    def wrapped(*a, **k):
        count[0] += 1
        if count[0] == calls:
            raise KeyboardInterrupt
        return original(*a, **k)

    monkeypatch.setattr(target, name, wrapped)


def _no_partial_files(folder: Path):
    assert not [p for p in folder.rglob("*") if p.name.endswith(".tmp")], "a temporary file was left behind"


def test_ctrl_c_in_simulate_is_one_line_and_the_run_resumes(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    _interrupt_after(monkeypatch, Simulator, "forward", 5)  # inside the third frame (2 steps each)
    assert main([*SMALL, "--steps", "8", "--out", str(out)]) == EXIT_INTERRUPTED
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "stopped at step 4" in err and "checkpoint at step 4" in err and "--resume" in err
    _no_partial_files(out)
    assert sorted(p.name for p in (out / "frames").iterdir()) == [
        f"frame_00000{s}.{ext}" for s in (0, 2, 4) for ext in ("npz", "ply")]  # fmt: skip
    assert not (out / "summary.json").exists()
    monkeypatch.undo()
    assert main([*SMALL, "--steps", "8", "--out", str(out), "--resume"]) == 0
    full = tmp_path / "full"
    assert main([*SMALL, "--steps", "8", "--out", str(full)]) == 0
    for name in ("frame_000006.npz", "frame_000008.npz"):
        a, b = np.load(out / "frames" / name), np.load(full / "frames" / name)
        assert np.array_equal(a["positions"], b["positions"])


def test_ctrl_c_while_a_frame_is_written_leaves_no_torn_file(tmp_path, monkeypatch, capsys):
    import torchsph.io.frames as frames

    out = tmp_path / "run"
    _interrupt_after(monkeypatch, frames.np, "ascontiguousarray", 3)  # inside the third PLY write (step 4)
    assert main([*SMALL, "--steps", "8", "--out", str(out)]) == EXIT_INTERRUPTED
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "stopped at step" in err
    _no_partial_files(out)
    assert not (out / "frames" / "frame_000004.ply").exists()


def test_ctrl_c_in_generate_says_how_many_trajectories_are_complete(tmp_path, monkeypatch, capsys):
    from tests.data.test_data_generate import TINY
    from torchsph.data import generate as gen

    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY)
    out = tmp_path / "data"
    _interrupt_after(monkeypatch, gen, "_simulate_group", 2)  # after the first group (2 trajectories)
    assert main(["generate", str(spec), "--out", str(out), "--quiet", "--threads", "1"]) == EXIT_INTERRUPTED
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "2 of 5 trajectories are complete" in err and "run the same command" in err
    _no_partial_files(out)
    monkeypatch.undo()
    assert main(["generate", str(spec), "--out", str(out), "--quiet", "--threads", "1"]) == 0
