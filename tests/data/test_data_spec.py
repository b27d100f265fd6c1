"""Spec validation (errors name the key) and per-trajectory reproducible sampling."""

import copy
import sys
from pathlib import Path

import numpy as np
import pytest

from torchsph.data.families import sample_trajectory, trajectory_seed
from torchsph.data.spec import load_spec, parse_spec

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

BASE = {
    "family": "drops",
    "dim": 2,
    "splits": {"train": 3, "valid": 1},
    "trajectory": {"frames": 8, "write_every": 2},
    "box": {"size": [0.4, 0.4]},
    "solver": {"spacing": 0.02, "dt": 0.002, "viscosity": [0.001, 0.01]},
    "fluid": {
        "count": [1, 3],
        "shapes": ["block", "ball"],
        "size": [[0.06, 0.2], [0.06, 0.2]],
        "velocity": [[-1, 1], [-1, 0]],
    },
    "small": {"splits": {"train": 1}},
}


def spec_with(path, value, base=None):
    """A copy of ``base`` (default :data:`BASE`) with the key at ``path`` set to ``value``."""
    raw = copy.deepcopy(BASE if base is None else base)
    node = raw
    for k in path[:-1]:
        node = node.setdefault(k, {})
    node[path[-1]] = value
    return raw


@pytest.mark.parametrize(
    ("path", "value", "key"),
    [
        (("colour",), "blue", "colour"),
        (("fluid", "sizes"), 1, "fluid.sizes"),
        (("fluid", "size"), [[0.3, 0.1], [0.1, 0.2]], "fluid.size[0]"),
        (("fluid", "size"), [[0.1, 0.2], [0.1, 0.5]], "fluid.size[1]"),
        (("solver", "viscosity"), [0.1, 0.01], "solver.viscosity"),
        (("solver", "dt"), -1.0, "solver.dt"),
        (("box", "size"), [0.41, 0.4], "box.size[0]"),
        (("trajectory", "frames"), 3, "trajectory.frames"),
        (("splits", "train"), 0, "splits.train"),
        (("family",), "tornado", "family"),
        (("fluid", "shapes"), ["cube"], "fluid.shapes"),
        (("fluid", "region"), [[0.0, 0.5], [0.0, 0.4]], "fluid.region[0]"),
        (("output", "formats"), ["vtk"], "output.formats"),
        (("small", "trajectory"), {"frame": 3}, "small.trajectory.frame"),
    ],
)
def test_bad_specs_name_the_key(path, value, key):
    with pytest.raises(ValueError, match=key.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        parse_spec(spec_with(path, value), small=path[0] == "small")


def test_missing_required_key():
    raw = copy.deepcopy(BASE)
    del raw["solver"]["spacing"]
    with pytest.raises(ValueError, match=r"solver\.spacing"):
        parse_spec(raw)


def test_multilevel_spec_builds_the_vorticity_config_it_names():
    """``solver.vorticity = "multilevel"`` and its ``[vorticity]`` table reach the solver config;
    ``"none"`` gives none, and a table without ``"multilevel"`` is refused."""
    from torchsph.data.simulate import solver_config
    from torchsph.vorticity import VorticityConfig

    plain = solver_config(parse_spec(BASE))
    assert plain.vorticity is None
    default = solver_config(parse_spec(spec_with(("solver", "vorticity"), "multilevel")))
    assert default.vorticity == VorticityConfig()
    raw = spec_with(("solver", "vorticity"), "multilevel")
    raw["vorticity"] = {"levels": 2, "eps": [0.5, 0.1], "k_deform": 0.3}
    cfg = solver_config(parse_spec(raw)).vorticity
    assert (cfg.levels, tuple(cfg.eps), cfg.k_deform) == (2, (0.5, 0.1), 0.3)
    assert (plain.spacing, plain.dt, plain.dim) == (0.02, 0.002, 2)
    raw = copy.deepcopy(BASE)
    raw["vorticity"] = {"levels": 2}
    with pytest.raises(ValueError, match="solver.vorticity is 'none'"):
        parse_spec(raw)


def test_small_overrides_and_hash():
    full, small = parse_spec(BASE), parse_spec(BASE, small=True)
    assert full.split_sizes()["train"] == 3 and small.split_sizes()["train"] == 1
    assert small.values["trajectory"] == full.values["trajectory"]
    assert full.hash != small.hash and parse_spec(copy.deepcopy(BASE)).hash == full.hash
    with pytest.raises(ValueError, match="small"):
        parse_spec({k: v for k, v in BASE.items() if k != "small"}, small=True)


def test_sampling_reproducible_and_inside_box():
    spec = parse_spec(BASE)
    a, b = sample_trajectory(spec, "train", 1), sample_trajectory(spec, "train", 1)
    assert np.array_equal(a.positions.numpy(), b.positions.numpy()) and a.viscosity == b.viscosity
    others = [sample_trajectory(spec, s, i, k) for s, i, k in (("train", 2, 0), ("valid", 1, 0), ("train", 1, 1))]
    assert all(o.seed != a.seed for o in others)
    assert len({trajectory_seed(spec.trajectory_hash, 0, "train", i) for i in range(100)}) == 100
    for i in range(20):
        init = sample_trajectory(spec, "train", i)
        x = init.positions.numpy()
        assert (x > 0).all() and (x < 0.4).all()
        assert len(np.unique(np.round(x / 0.02 - 0.5).astype(int), axis=0)) == len(x)  # lattice, no duplicates
        assert 0.001 <= init.viscosity <= 0.01
        assert (init.velocities[:, 1] <= 0).all()


def test_trajectories_survive_more_trajectories_but_not_other_physics():
    spec = parse_spec(BASE)
    more = parse_spec(spec_with(("splits", "train"), 50))
    renamed = parse_spec(spec_with(("name",), "other"))
    thicker = parse_spec(spec_with(("solver", "viscosity"), [0.001, 0.02]))
    a = sample_trajectory(spec, "train", 2)
    assert more.hash != spec.hash and more.trajectory_hash == spec.trajectory_hash == renamed.trajectory_hash
    assert np.array_equal(sample_trajectory(more, "train", 2).positions.numpy(), a.positions.numpy())
    assert thicker.trajectory_hash != spec.trajectory_hash
    assert sample_trajectory(thicker, "train", 2).seed != a.seed


def test_dam_break_block_in_corner():
    raw = spec_with(("family",), "dam_break")
    raw["fluid"].update(count=1, shapes=["block"])
    init = sample_trajectory(parse_spec(raw), "test", 0)
    assert init.positions.min().item() == pytest.approx(0.01)


SHIPPED = sorted(p.stem for p in (Path(__file__).resolve().parents[2] / "datasets").glob("*.toml"))


def _merged(raw: dict, small: bool) -> dict:
    """The raw TOML with its ``[small]`` tables merged in (an independent reading of the file)."""
    out = copy.deepcopy(raw)
    for section, table in (raw.get("small", {}) if small else {}).items():
        out.setdefault(section, {}).update(table)
    return out


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_specs_give_the_trajectories_their_files_describe(name):
    """Every shipped spec parses, full and small, into the numbers its TOML states, and its first
    trajectories are lattices of the stated spacing inside the stated box, with a viscosity
    in the stated range."""
    from torchsph.data.simulate import solver_config

    path = Path(__file__).resolve().parents[2] / "datasets" / f"{name}.toml"
    assert len(SHIPPED) >= 6
    raw = tomllib.loads(path.read_text())
    for small in (False, True):
        spec = load_spec(path, small=small)
        want = _merged(raw, small)
        assert spec.values["name"] == name and spec.dim == raw["dim"] == len(raw["box"]["size"])
        assert spec.frames == want["trajectory"]["frames"] and spec.spacing == raw["solver"]["spacing"]
        for split, count in want["splits"].items():
            assert spec.split_sizes()[split] == count, (split, small)
        cfg = solver_config(spec)
        assert (cfg.dim, cfg.spacing, cfg.dt) == (raw["dim"], raw["solver"]["spacing"], raw["solver"]["dt"])
        assert (cfg.vorticity is not None) == (raw["solver"].get("vorticity", "none") == "multilevel")
        box = np.asarray(want["box"]["size"])
        nu = raw["solver"].get("viscosity", 0.0)
        lo, hi = (nu, nu) if np.isscalar(nu) else nu
        for index in range(2):
            init = sample_trajectory(spec, "train", index)
            x = init.positions.numpy()
            assert x.ndim == 2 and x.shape[1] == spec.dim and len(x) > 10, x.shape
            assert (x > 0).all() and (x < box).all()
            sites = np.round(x / spec.spacing - 0.5)
            assert len(np.unique(sites.astype(int), axis=0)) == len(x)  # distinct lattice sites
            if name != "taylor_green_2d":  # the vortex's particles start on the lattice exactly
                assert np.allclose(x, (sites + 0.5) * spec.spacing, atol=1e-5)
            assert lo - 1e-12 <= init.viscosity <= hi + 1e-12
            assert np.isfinite(init.velocities.numpy()).all()


OBSTACLE_3D = {
    "family": "drops",
    "dim": 3,
    "splits": {"train": 1},
    "trajectory": {"frames": 7},
    "box": {"size": [0.4, 0.5, 0.4]},
    "solver": {"spacing": 0.02, "dt": 0.001},
    "fluid": {"size": [[0.06, 0.08]] * 3, "region": [[0.1, 0.3], [0.3, 0.5], [0.1, 0.3]]},
    "obstacle": {"size": 0.16, "centre": [0.2, 0.1, 0.2]},
}


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"centre": [0.05, 0.1, 0.2]}, r"obstacle\.centre\[0\]"),
        ({"size": -1.0}, r"obstacle\.size"),
        ({"centre": [0.2, 0.3, 0.2]}, r"fluid\.region overlaps the obstacle"),
        ({"mesh": "no_such_mesh.obj"}, r"obstacle\.mesh"),
        ({"colour": 1}, r"obstacle\.colour"),
    ],
)
def test_bad_obstacles_name_the_key(change, key):
    raw = copy.deepcopy(OBSTACLE_3D)
    raw["obstacle"].update(change)
    with pytest.raises(ValueError, match=key):
        parse_spec(raw)


def test_obstacle_needs_3d_and_is_optional():
    assert parse_spec(OBSTACLE_3D).values["obstacle"]["mesh"] == "default"
    assert parse_spec(BASE).values["obstacle"] is None
    raw = copy.deepcopy(BASE)
    raw["obstacle"] = {"size": 0.1, "centre": [0.2, 0.2]}
    with pytest.raises(ValueError, match="obstacle needs dim = 3"):
        parse_spec(raw)
