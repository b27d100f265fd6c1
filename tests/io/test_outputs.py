"""Outputs people open: PLY frames, renders, TensorBoard events, checkpoints and resume."""

import io
import json
import re

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from torchsph.cli import main
from torchsph.io.checkpoint import decode_object, encode_object, load_checkpoint, save_checkpoint
from torchsph.io.frames import PLY_PROPERTIES, write_state_ply
from torchsph.io.monitor import ProgressBar, TensorBoardMonitor
from torchsph.io.render import colormap, render_particles
from torchsph.state import BoundaryParticles, ParticleState

_PLY_TYPES = {"float": "<f4", "double": "<f8", "int": "<i4", "uint": "<u4", "uchar": "u1", "short": "<i2"}

SMALL = ["dam_break", "--dim", "2", "--particles", "6x8", "--frame-every", "10", "--quiet"]


def parse_ply(path):
    """A plain binary little-endian PLY vertex reader, independent of torchsph and trimesh."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    lines = raw[:end].decode("ascii").splitlines()
    assert lines[0] == "ply" and lines[1] == "format binary_little_endian 1.0"
    count, fields = None, []
    for line in lines[2:]:
        words = line.split()
        if words[0] == "element":
            assert words[1] == "vertex"
            count = int(words[2])
        elif words[0] == "property":
            fields.append((words[2], _PLY_TYPES[words[1]]))
    data = np.frombuffer(raw[end:], dtype=np.dtype(fields), count=count)
    assert end + data.nbytes == len(raw), "trailing bytes after the vertex data"
    return data


def _state(dim, n=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, dim, generator=g, dtype=torch.float64)
    v = torch.randn(n, dim, generator=g, dtype=torch.float64)
    active = torch.ones(n, dtype=torch.bool)
    active[2] = False
    st = ParticleState.from_positions(x, 0.5, velocities=v)
    return st.replace(active=active, particle_type=torch.arange(n) % 3)


@pytest.mark.parametrize("dim", [2, 3])
def test_ply_round_trip_through_trimesh_and_a_plain_parser(tmp_path, dim):
    st = _state(dim)
    rho = torch.linspace(990, 1010, st.num_particles, dtype=torch.float64)
    w = torch.randn(st.num_particles, 3, dtype=torch.float64)
    path = write_state_ply(tmp_path / "f.ply", st, density=rho, vorticity=w, comment="test frame")
    keep = st.active.numpy()
    x3 = np.zeros((st.num_particles, 3))
    x3[:, :dim] = st.positions.numpy()
    v3 = np.zeros((st.num_particles, 3))
    v3[:, :dim] = st.velocities.numpy()
    plain = parse_ply(path)
    loaded = trimesh.load(path)
    via_trimesh = loaded.metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_allclose(np.asarray(loaded.vertices), x3[keep], rtol=1e-6)
    for data in (plain, via_trimesh):
        assert list(data.dtype.names) == [p[0] for p in PLY_PROPERTIES]
        assert len(data) == keep.sum() == st.num_particles - 1
        np.testing.assert_allclose(np.stack([data[a] for a in "xyz"], 1), x3[keep], rtol=1e-6)
        np.testing.assert_allclose(np.stack([data["v" + a] for a in "xyz"], 1), v3[keep], rtol=1e-6)
        np.testing.assert_allclose(np.stack([data["w" + a] for a in "xyz"], 1), w.numpy()[keep], rtol=1e-6)
        np.testing.assert_allclose(data["density"], rho.numpy()[keep], rtol=1e-6)
        np.testing.assert_array_equal(data["type"], st.particle_type.numpy()[keep])
        np.testing.assert_array_equal(data["id"], np.nonzero(keep)[0])
    if dim == 2:
        assert np.all(plain["z"] == 0) and np.all(plain["vz"] == 0)


def test_ply_2d_scalar_vorticity_goes_to_wz_and_shapes_are_checked(tmp_path):
    st = _state(2).replace(active=torch.ones(7, dtype=torch.bool))
    data = parse_ply(write_state_ply(tmp_path / "f.ply", st, vorticity=torch.arange(7.0)))
    np.testing.assert_array_equal(data["wz"], np.arange(7.0))
    assert np.all(data["wx"] == 0) and np.all(data["density"] == 0)  # no density given: zeros
    with pytest.raises(ValueError, match="vorticity must have shape"):
        write_state_ply(tmp_path / "g.ply", st, vorticity=torch.zeros(7, 2))


def test_colormap_runs_blue_to_red_and_render_puts_particles_where_they_are():
    rgb = colormap(np.array([0.0, 0.5, 1.0]), vmax=1.0)
    assert rgb[0, 2] > 150 and rgb[0, 0] < 50  # blue
    assert rgb[2, 0] > 200 and rgb[2, 2] < 50  # red
    x = np.array([[0.25, 0.75, 0.0], [0.75, 0.25, 0.5]])
    img = render_particles(x, np.array([0.0, 1.0]), (0, 0, 0), (1, 1, 1), width=101, radius_px=2)
    assert img.shape == (101, 101, 3)
    assert img[25, 25, 2] > 100 and img[25, 25, 0] < 50  # the blue one at x = 0.25, y = 0.75 (dimmed: farther)
    assert img[75, 75, 0] > 200  # the red one at x = 0.75, y = 0.25 (image rows grow downwards)
    assert tuple(img[50, 50]) == (24, 24, 28)  # background between them


def test_render_nearest_particle_wins():
    # two particles at the same x, y: the one with larger z (nearer the camera) is drawn
    x = np.array([[0.5, 0.5, 0.9], [0.5, 0.5, 0.1]])
    for order in ([0, 1], [1, 0]):
        img = render_particles(x[order], np.array([1.0, 0.0])[order], (0, 0), (1, 1), width=21, vmax=1.0)
        assert img[10, 10, 0] > 200 and img[10, 10, 2] < 60


def test_progress_bar_reports_rate_and_eta():
    buf = io.StringIO()
    bar = ProgressBar(100, stream=buf, min_interval_s=0.0)
    bar.update(50, "density_err=0.01")
    bar.update(100)
    text = buf.getvalue()
    draws = [d for d in re.split(r"[\r\n]", text) if d.strip()]
    half = [d for d in draws if " 50/100 steps" in d]
    assert len(half) == 1 and half[0].startswith("[##############--------------] 50/100 steps")
    assert "steps/s" in half[0] and "ETA" in half[0] and "density_err=0.01" in half[0]
    assert draws[-1].startswith("[" + "#" * 28 + "] 100/100 steps") and text.endswith("\n")  # closed at the total


def _accumulator(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    acc.Reload()
    return acc


def test_simulate_writes_tensorboard_events_ply_renders_and_animation(tmp_path, capsys):
    rc = main(["simulate", *SMALL[:-1], "--steps", "30", "--out", str(tmp_path), "--tensorboard-mesh-every", "2"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "30/30 steps" in err and "steps/s" in err and "ETA" in err  # progress bar on stderr
    acc = _accumulator(tmp_path / "tensorboard")
    tags = acc.Tags()
    for tag in (
        "diag/density_error_mean", "diag/density_error_max", "diag/pressure_iterations", "diag/kinetic_energy",
        "diag/cfl", "diag/density_error_max/chunk_max", "run/active_particles", "run/step_time_s",
    ):  # fmt: skip
        assert tag in tags["scalars"], tag
    assert [e.step for e in acc.Scalars("diag/cfl")] == [10, 20, 30]
    assert [e.step for e in acc.Scalars("run/active_particles")] == [0, 10, 20, 30]  # frame 0: the initial state
    assert [e.value for e in acc.Scalars("run/active_particles")] == [48, 48, 48, 48]
    assert "render" in tags["images"] and len(acc.Images("render")) == 4
    assert {"particles_VERTEX", "particles_COLOR", "scene/settings/text_summary"} <= set(tags["tensors"])
    assert [e.step for e in acc.Tensors("particles_VERTEX")] == [0, 20]  # every 2nd frame
    assert {"_hparams_/experiment", "_hparams_/session_start_info"} <= set(acc.PluginTagToContent("hparams"))
    plys = sorted(p.name for p in (tmp_path / "frames").glob("*.ply"))
    assert plys == [f"frame_{s:06d}.ply" for s in (0, 10, 20, 30)]
    pngs = sorted((tmp_path / "renders").glob("frame_*.png"))
    assert len(pngs) == 4 and Image.open(pngs[0]).size[0] == 640
    with Image.open(tmp_path / "renders" / "animation.gif") as gif:
        assert gif.n_frames == 4
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outputs"]["animation"].endswith("animation.gif")


def test_monitor_logs_per_level_diagnostics_generically(tmp_path):
    mon = TensorBoardMonitor(tmp_path, mesh_every=0)
    st = _state(3)
    stacked = {"enstrophy": torch.tensor([[1.0, 2.0], [3.0, 4.0]]), "deformable_cells": torch.tensor([[5, 6], [7, 8]])}
    mon.frame(2, st, stacked, 0.01)
    mon.close()
    acc = _accumulator(tmp_path)
    assert [e.value for e in acc.Scalars("diag/enstrophy/level_1")] == [4.0]
    assert [e.value for e in acc.Scalars("diag/deformable_cells/level_0")] == [7.0]
    assert [e.value for e in acc.Scalars("run/active_particles")] == [6.0]


def test_checkpoint_round_trips_dataclass_state_with_weights_only(tmp_path):
    from torchsph.vorticity.multilevel import LevelState, VorticityState

    st = _state(3)
    level = LevelState(torch.rand(4, 3), torch.rand(4, 3), torch.rand(4) > 0.5, torch.tensor(4), torch.tensor(2), True)
    carried = VorticityState(levels=(level,), particle_vorticity=torch.rand(3, 3), num_scenes=1)
    st = st.replace(step=17, vorticity=carried)
    path = save_checkpoint(tmp_path / "c.pt", st, extra={"history": [{"a": 1.0}]})
    torch.load(path, weights_only=True)  # plain containers only
    back, extra = load_checkpoint(path)
    assert back.step == 17 and extra == {"history": [{"a": 1.0}]}
    for name in ("positions", "velocities", "masses", "particle_type", "active"):
        assert torch.equal(getattr(back, name), getattr(st, name)), name
    assert isinstance(back.vorticity, VorticityState) and back.vorticity.levels[0].sampled
    assert torch.equal(back.vorticity.levels[0].eigenvalues, level.eigenvalues)
    assert torch.equal(back.vorticity.particle_vorticity, carried.particle_vorticity)
    assert decode_object(encode_object([carried, {"k": (1, 2)}]))[1] == {"k": (1, 2)}
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt is not a readable torchsph checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")


def test_a_checkpoint_that_names_another_callable_runs_nothing(tmp_path):
    """The exploit of a checkpoint naming ``os.system`` through a torchsph module: refused, nothing run."""
    marker = tmp_path / "pwned"
    path = save_checkpoint(tmp_path / "c.pt", _state(3))
    data = torch.load(path, weights_only=True)
    for name in ("torchsph.io.checkpoint:os.system", "torchsph.checkpoint:os.system", "os:system",
                 "torchsph.state:ParticleState"):  # fmt: skip
        data["vorticity"] = {"__dataclass__": name, "fields": {"command": f"touch {marker}"}}
        torch.save(data, path)
        with pytest.raises(ValueError, match="not a checkpointable torchsph class"):
            load_checkpoint(path)
        assert not marker.exists()
    with pytest.raises(TypeError, match="cannot be checkpointed"):
        encode_object(BoundaryParticles(positions=torch.rand(4, 3), mass=torch.rand(4)))


@pytest.mark.parametrize("vorticity", ["none", "multilevel"])
def test_resumed_run_reproduces_the_uninterrupted_one_exactly(tmp_path, vorticity):
    quiet = [*SMALL, "--no-tensorboard", "--render-every", "0", "--frame-format", "npz", "--checkpoint-every", "1",
             "--vorticity", vorticity]  # fmt: skip
    assert main(["simulate", *quiet, "--steps", "40", "--out", str(tmp_path / "full")]) == 0
    assert main(["simulate", *quiet, "--steps", "20", "--out", str(tmp_path / "part")]) == 0
    assert main(["simulate", *quiet, "--steps", "40", "--out", str(tmp_path / "part"), "--resume"]) == 0
    full, _ = load_checkpoint(tmp_path / "full" / "checkpoint.pt")
    part, extra = load_checkpoint(tmp_path / "part" / "checkpoint.pt")
    assert full.step == part.step == 40
    assert torch.equal(full.positions, part.positions) and torch.equal(full.velocities, part.velocities)
    if vorticity == "multilevel":  # the carried multi-level state went through the checkpoint too
        assert torch.equal(full.vorticity.particle_vorticity, part.vorticity.particle_vorticity)
        for a, b in zip(full.vorticity.levels, part.vorticity.levels):
            assert torch.equal(a.eigenvalues, b.eigenvalues) and a.sampled == b.sampled
    else:
        assert full.vorticity is None
    assert [h["step"] for h in extra["history"]] == [10, 20, 30, 40]
    a = np.load(tmp_path / "full" / "frames" / "frame_000030.npz")
    b = np.load(tmp_path / "part" / "frames" / "frame_000030.npz")
    assert np.array_equal(a["positions"], b["positions"])
    summary = json.loads((tmp_path / "part" / "summary.json").read_text())
    assert summary["resumed_from_step"] == 20 and len(summary["history"]) == 4


def test_resume_of_a_different_scene_is_refused(tmp_path, capsys):
    quiet = [*SMALL, "--no-tensorboard", "--render-every", "0", "--steps", "10", "--out", str(tmp_path)]
    assert main(["simulate", *quiet]) == 0
    rc = main(["simulate", *quiet[:4], "7x8", *quiet[5:], "--resume"])
    assert rc == 2 and "--resume" in capsys.readouterr().err


def test_frame_vorticity_is_the_sph_curl_of_a_rigid_rotation_without_the_method():
    from torchsph.io.frames import frame_fields
    from torchsph.scene.builtin import dam_break
    from torchsph.sph.pcisph import lattice_gradient_moment

    scene = dam_break(dim=2, particles=(12, 12), dtype=torch.float64)
    sim = scene.simulator()
    st = scene.state
    sim.fit_capacities(st)
    centre = st.positions.mean(0)
    r = st.positions - centre
    omega = 2.0  # rad/s counter-clockwise: vorticity 2 * omega in z
    st = st.replace(velocities=omega * torch.stack([-r[:, 1], r[:, 0]], 1))
    rho, w, source = frame_fields(sim, st)
    assert source == "sph_curl" and w.shape == (144, 3)
    inner = (r.abs() < 0.15).all(1)  # full neighbourhoods
    # the uncorrected SPH curl sees 2 omega times the lattice's gradient moment (0.81 in 2D)
    moment = lattice_gradient_moment(0.05, scene.config.support_radius, 2, float(st.masses[0]), 1000.0)
    assert 0.7 < moment < 0.9
    assert torch.allclose(w[inner, 2], torch.full_like(w[inner, 2], 2 * omega * moment), rtol=0.01)
    assert torch.all(w[:, :2] == 0)
    assert torch.allclose(rho[inner], torch.full_like(rho[inner], 1000.0), rtol=0.02)


def test_a_diverging_run_writes_only_finite_frames_and_reports(tmp_path, capsys):
    args = ["simulate", "dam_break", "--dim", "2", "--particles", "6x8", "--steps", "60", "--frame-every", "5",
            "--dt", "0.03", "--quiet", "--no-tensorboard", "--out", str(tmp_path)]  # fmt: skip
    assert main(args) == 2
    assert "simulation diverged at step" in capsys.readouterr().err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "diverged"
    plys = sorted((tmp_path / "frames").glob("*.ply"))
    assert plys and len(plys) == len(summary["history"]) + 1  # frame 0 and every good frame
    for path in plys:
        data = parse_ply(path)
        assert all(np.isfinite(data[name]).all() for name in data.dtype.names), path.name
    assert summary["history"][-1]["step"] < summary["steps"]
