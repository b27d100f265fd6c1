"""The command line: simulate, bench --json, info."""

import json
import subprocess
import sys

from torchsph.cli import main


def test_simulate_writes_frames_and_summary(tmp_path):
    rc = main(
        ["simulate", "dam_break", "--dim", "2", "--particles", "6x8", "--steps", "20", "--frame-every", "10",
         "--out", str(tmp_path), "--quiet"]
    )  # fmt: skip
    assert rc == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["particles"] == 48 and len(summary["history"]) == 2
    frames = sorted((tmp_path / "frames").glob("*.npz"))
    assert [f.name for f in frames] == ["frame_000000.npz", "frame_000010.npz", "frame_000020.npz"]
    initial = __import__("numpy").load(frames[0])
    scene = __import__("torchsph").dam_break(dim=2, particles=(6, 8))
    assert (initial["positions"] == scene.state.positions.numpy()).all()  # frame 0 is the initial state


def test_bench_json_has_the_promised_fields(capsys):
    rc = main(["bench", "--scene", "dam_break", "--dim", "2", "--particles", "6x8", "--steps", "3", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "particles", "steps", "steps_per_s", "density_error_mean", "pcisph_iterations_mean", "max_speed",
        "particles_outside", "device", "threads", "neighbor_backend", "stage_time_s",
    ):  # fmt: skip
        assert key in out, key
    assert out["particles"] == 48 and out["steps"] == 3
    assert set(out["stage_time_s"]) == {"neighbors", "density", "forces", "pressure", "integrate"}


def test_flags_and_set_reach_the_config(tmp_path, capsys):
    """Named flags and --set overrides end up in the simulator's config (summary.json records it)."""
    rc = main(
        ["simulate", "dam_break", "--dim", "2", "--particles", "6x8", "--steps", "4", "--frame-every", "2",
         "--out", str(tmp_path), "--quiet", "--render-every", "0", "--no-tensorboard", "--dtype", "float64",
         "--spacing", "0.04", "--viscosity", "0.02", "--pressure-iterations", "4", "--set", "solver.dt=0.001",
         "--set", "material.rest_density=998.0", "--vorticity", "multilevel", "--vorticity-ratio", "3",
         "--vorticity-form", "splishsplash", "--k-deform", "0.3", "--set", "vorticity.levels=2",
         "--vorticity-eps", "0.5,0.1"]
    )  # fmt: skip
    assert rc == 0
    cfg = json.loads((tmp_path / "summary.json").read_text())["config"]
    assert (cfg["spacing"], cfg["viscosity"], cfg["pressure_iterations"], cfg["dt"], cfg["rest_density"]) == (
        0.04, 0.02, 4, 0.001, 998.0
    )
    v = cfg["vorticity"]
    assert (v["levels"], v["ratio"], v["form"], v["k_deform"], v["eps"]) == (2, 3, "splishsplash", 0.3, [0.5, 0.1])
    frame = __import__("numpy").load(tmp_path / "frames" / "frame_000004.npz")
    assert frame["positions"].dtype == __import__("numpy").float64
    rc = main(["simulate", "dam_break", "--dim", "2", "--out", str(tmp_path / "x"), "--set", "domain.size=[1, 1]"])
    assert rc == 2 and "applies to scene files" in capsys.readouterr().err


def test_a_command_leaves_the_thread_count_as_it_found_it(capsys):
    import torch

    before = torch.get_num_threads()
    assert before != 1  # the suite runs with 2 threads (conftest)
    rc = main(["bench", "--scene", "dam_break", "--dim", "2", "--particles", "4x4", "--steps", "1", "--warmup", "0",
               "--threads", "1", "--json"])  # fmt: skip
    assert rc == 0 and json.loads(capsys.readouterr().out)["threads"] == 1
    assert torch.get_num_threads() == before


def test_bad_cli_value_is_a_clear_error(capsys, tmp_path):
    rc = main(["simulate", "dam_break", "--dim", "2", "--dt", "-1", "--steps", "1", "--out", str(tmp_path)])
    assert rc == 2
    assert "dt must be finite and > 0" in capsys.readouterr().err


def test_info_runs_as_module():
    out = subprocess.run(
        [sys.executable, "-m", "torchsph", "info", "--json"], capture_output=True, text=True, check=True
    )
    info = json.loads(out.stdout)
    assert info["cuda_status"].startswith("unverified") or info["cuda_available"]
    assert "torch" in info["neighbor_backends"]["available"]


def test_outputs_never_overwrite_a_foreign_folder_or_an_old_run(tmp_path, capsys):
    small = ["simulate", "dam_break", "--dim", "2", "--particles", "4x4", "--steps", "2", "--frame-every", "2",
             "--quiet", "--render-every", "0", "--no-tensorboard"]  # fmt: skip
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "metadata.json").write_text("user data")
    assert main([*small, "--out", str(mine)]) == 2
    assert "is not empty (metadata.json)" in capsys.readouterr().err
    assert (mine / "metadata.json").read_text() == "user data" and sorted(p.name for p in mine.iterdir()) == [
        "metadata.json"
    ]
    run = tmp_path / "run"
    assert main([*small, "--out", str(run)]) == 0
    capsys.readouterr()
    assert main([*small, "--out", str(run)]) == 2
    assert "holds a run: pass --resume" in capsys.readouterr().err
    assert main([*small, "--out", str(tmp_path / "new"), "--resume"]) == 2
    assert "--resume: no checkpoint at" in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    assert main([*small, "--out", str(tmp_path / "afile")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


def test_generate_refuses_a_foreign_folder(tmp_path, capsys):
    from pathlib import Path

    spec = Path(__file__).resolve().parents[2] / "datasets" / "water_drop_2d.toml"
    (tmp_path / "metadata.json").write_text("user data")
    assert main(["generate", str(spec), "--small", "--out", str(tmp_path), "--quiet"]) == 2
    assert "holds no torchsph dataset generation" in capsys.readouterr().err
    assert (tmp_path / "metadata.json").read_text() == "user data"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metadata.json"]
