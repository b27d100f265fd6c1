"""A dataset spec's ``[solver]`` is the scene files' schema (SPHConfig) plus the randomisation."""

import copy
import dataclasses

import pytest
from test_data_spec import BASE
from test_data_taylor_green import TGV

from torchsph.data.spec import SCHEMA, SOLVER_CONFIG_KEYS, parse_spec, solver_config
from torchsph.simulator.config import SPHConfig

DROPS = {k: v for k, v in BASE.items() if k != "small"}
TAYLOR_GREEN = {**TGV, "solver": {"spacing": 0.02, "dt": 0.002}}


def with_solver(base, **solver):
    raw = copy.deepcopy(base)
    raw["solver"].update(solver)
    return raw


def test_every_sphconfig_field_has_a_place_in_the_solver_table():
    fields = {f.name for f in dataclasses.fields(SPHConfig)} - {"dim", "vorticity", "periodic"}
    assert fields <= set(SCHEMA["solver"]) | set(SOLVER_CONFIG_KEYS)


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("rest_density", 500.0, 500.0),
        ("pressure_tolerance", 0.01, 0.01),
        ("max_pressure_iterations", 20, 20),
        ("density_kernel", "poly6", "poly6"),
        ("gravity", [0.0, -5.0], (0.0, -5.0)),
        ("divergence_density_error", 0.3, 0.3),
        ("neighbor_backend", "torch", "torch"),
        ("pressure_gradient_correction", False, False),
        ("support_radius", 0.06, 0.06),
        ("pressure_stiffness", 0.1, 0.1),
    ],
)
def test_config_keys_reach_the_solver(key, value, expected):
    spec = parse_spec(with_solver(DROPS, **{key: value}))
    assert getattr(solver_config(spec), key) == expected
    assert getattr(solver_config(parse_spec(DROPS)), key) != expected  # the default differs: the key did it


def test_dataset_keys_reach_the_solver():
    cfg = solver_config(parse_spec(with_solver(DROPS, support_ratio=3.0, pressure_iterations=5)))
    assert cfg.support_radius == pytest.approx(0.06) and cfg.pressure_iterations == 5
    assert cfg.viscosity == 0.0  # each trajectory carries its own, drawn from solver.viscosity


@pytest.mark.parametrize(
    ("solver", "key"),
    [
        ({"rest_density": -1.0}, "solver.rest_density"),
        ({"density_kernel": "cubic"}, "solver.density_kernel"),
        ({"gravity": [0.0]}, "solver.gravity"),
        ({"max_pressure_iterations": 1}, "solver.max_pressure_iterations"),
        ({"periodic": [True, True]}, "solver.periodic"),
        ({"support_radius": 0.05, "support_ratio": 2.5}, "solver.support_radius"),
        ({"support_radius": 0.02}, "solver.support_radius=0.02"),
    ],
)
def test_bad_config_values_name_the_key(solver, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        parse_spec(with_solver(DROPS, **solver))


@pytest.mark.parametrize("key", ["gravity", "density_reference"])
def test_periodic_family_refuses_the_keys_it_sets(key):
    value = [0.0, -9.81] if key == "gravity" else "rest"
    with pytest.raises(ValueError, match=rf"solver\.{key} is set by family 'taylor_green'"):
        parse_spec(with_solver(TAYLOR_GREEN, **{key: value}))
    cfg = solver_config(parse_spec(TAYLOR_GREEN))
    assert cfg.gravity == (0.0, 0.0) and cfg.density_reference == "mean" and cfg.periodic == (True, True)


def test_config_keys_enter_the_hash_only_when_given():
    # The resolved values of a spec without the SPHConfig keys are what they were before the
    # keys were accepted: this hash was computed before that change, so existing datasets keep
    # their trajectories.
    base = parse_spec(DROPS)
    assert "rest_density" not in base.values["solver"]
    heavier = parse_spec(with_solver(DROPS, rest_density=1200.0))
    assert heavier.trajectory_hash != base.trajectory_hash
    assert parse_spec(with_solver(DROPS, rest_density=1200.0)).trajectory_hash == heavier.trajectory_hash


def test_hash_of_a_spec_without_config_keys_is_unchanged():
    assert parse_spec(BASE).hash == "8858cae2e1dcdb8bee99552bf36b58f9f72816d201cc416a96e7386116c79419"
