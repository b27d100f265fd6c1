"""Sizes that cannot fit are refused before anything is allocated, with the estimate, the limit and the key."""

import pytest

from torchsph.cli import main
from torchsph.data.spec import parse_spec
from torchsph.errors import MEMORY_ENV, ResourceLimit, check_memory, memory_limit
from torchsph.scene.emitters import preallocate
from torchsph.scene.file import SceneSpec
from torchsph.state import ParticleState

SCENE = {
    "dim": 2,
    "domain": {"size": [0.4, 0.3]},
    "solver": {"spacing": 0.02},
    "fluid_blocks": [{"lo": [0.0, 0.0], "hi": [0.1, 0.1]}],
}


def test_the_limit_is_the_machine_memory_or_the_override(monkeypatch):
    monkeypatch.delenv(MEMORY_ENV, raising=False)
    limit, what = memory_limit()
    assert limit > 1 << 28 and what == "this machine's memory"
    monkeypatch.setenv(MEMORY_ENV, "2M")
    assert memory_limit() == (2 << 20, MEMORY_ENV)
    with pytest.raises(ResourceLimit, match=r"needs about 3 MiB of memory, more than TORCHSPH_MEMORY_LIMIT \(2 MiB\)"):
        check_memory("x", 3 << 20, "lower y")
    monkeypatch.setenv(MEMORY_ENV, "lots")
    with pytest.raises(ValueError, match="TORCHSPH_MEMORY_LIMIT must be a size"):
        memory_limit()


@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda d: d["solver"].__setitem__("spacing", 1e-6), "fluid_blocks[0]"),
        (lambda d: d.__setitem__("emitters", [{"position": [0.2, 0.2], "direction": [1, 0], "speed": 1.0,
                                               "capacity": 10**12}]), "emitters[0].capacity"),  # fmt: skip
        (lambda d: d["domain"].__setitem__("size", [1e5, 1e5]), "domain.size"),
    ],
)
def test_a_scene_too_large_is_refused_at_validation_naming_the_part(edit, key):
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in SCENE.items()}
    edit(data)
    with pytest.raises(ResourceLimit, match=f"of memory, more than .*lower {key.replace('[', '.').replace(']', '.')}"):
        SceneSpec.from_dict(data)


def test_builders_check_before_allocating():
    st = ParticleState.from_positions(__import__("torch").zeros(2, 3), 1.0)
    with pytest.raises(ResourceLimit, match="emitter slots"):
        preallocate(st, 10**12, [0.0, 0.0, 0.0])
    from torchsph.scene.builtin import fluid_block
    from torchsph.sph.boundary import box_wall_points

    with pytest.raises(ResourceLimit, match="a fluid block of 1000000x1000000x1000"):
        fluid_block([0, 0, 0], [10**6, 10**6, 1000], 0.01)
    with pytest.raises(ResourceLimit, match="wall lattice"):
        box_wall_points([0, 0, 0], [1e4, 1e4, 1e4], 0.01)


def test_huge_splits_and_frames_are_refused_at_parse_time(monkeypatch):
    from tests.data.test_data_generate import TINY  # the suite's tiny spec
    from torchsph.scene.file import tomllib

    raw = tomllib.loads(TINY)
    raw["splits"]["train"] = 10**11
    with pytest.raises(ResourceLimit, match="lower splits.train"):
        parse_spec(raw)
    raw = tomllib.loads(TINY)
    raw["trajectory"]["frames"] = 10**8
    with pytest.raises(ResourceLimit, match="lower trajectory.frames"):
        parse_spec(raw)
    raw = tomllib.loads(TINY)
    raw["trajectory"]["frames"] = 10**6  # fits the memory, but 2e6 solver steps (1 group, write_every 2)
    raw["splits"] = {"train": 1}
    monkeypatch.setenv("TORCHSPH_MAX_STEPS", "1e6")
    with pytest.raises(ResourceLimit, match=r"needs 2e\+06 solver steps .* TORCHSPH_MAX_STEPS = 1e\+06"):
        parse_spec(raw)
    monkeypatch.setenv("TORCHSPH_MAX_STEPS", "3e6")
    parse_spec(raw)  # the override allows it


def test_simulate_refuses_frames_that_cannot_fit_the_disk(tmp_path, capsys):
    rc = main(["simulate", "dam_break", "--dim", "2", "--steps", "2000000000", "--frame-every", "1", "--quiet",
               "--out", str(tmp_path / "run")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "of disk, more than is free" in err and "--frame-every" in err
    assert not (tmp_path / "run").exists()
