"""Scenario validation: defaults, and a ConfigError naming the key for every kind of bad input."""

from __future__ import annotations

import pytest

from wmr_hil.closed_loop.scenario import DEFAULT_POINTS, default_scenario_dict, load_scenario, scenario_from_dict
from wmr_hil.errors import ConfigError

POINTS = [list(p) for p in DEFAULT_POINTS]


def test_defaults():
    sc = load_scenario(None)
    assert sc.servo.law == "fang2002" and sc.sim.field_of_view
    assert (sc.start.x, sc.start.y, sc.start.theta) == (-1.0, 0.3, 0.3)
    assert sc.target_points.shape == (4, 3)
    assert scenario_from_dict(default_scenario_dict()).camera == sc.camera


def test_values_are_read_and_ints_widen_to_floats():
    sc = scenario_from_dict(
        {
            "target": {"points": POINTS},
            "start": {"x": -1, "y": 0.2, "theta": 0},
            "sim": {"field_of_view": False, "control_period": 0.005, "duration": 3},
            "controller": {"k_v": 2, "v_max": 0.5},
            "camera": {"fx": 500, "dist": [-0.1, 0.01, 0, 0]},
        }
    )
    assert not sc.sim.field_of_view and sc.sim.duration == 3.0 and isinstance(sc.start.x, float)
    assert sc.servo.law_params == {"k_v": 2.0} and sc.servo.v_max == 0.5
    assert sc.camera.fx == 500.0 and sc.camera.dist == (-0.1, 0.01, 0.0, 0.0)


@pytest.mark.parametrize(
    "data, message",
    [
        ({"sim": {"field_of_vew": False}}, r"\[sim\] has unknown keys \['field_of_vew'\]"),
        ({"simulation": {}}, r"unknown tables \['simulation'\]"),
        ({"sim": {"duration": "long"}}, r"\[sim\] duration must be float, got 'long'"),
        ({"sim": {"field_of_view": 1}}, r"\[sim\] field_of_view must be bool"),
        ({"start": {"x": True}}, r"\[start\] x must be float"),
        ({"camera": {"width": 640.5}}, r"\[camera\] width must be int"),
        ({"controller": {"law": "pid"}}, r"law 'pid' is unknown"),
        ({"controller": {"point": 9}}, r"point 9 is not an index"),
        ({"sim": {"integrator": "euler"}}, r"integrator must be 'exact' or 'rk4'"),
        ({"sim": {"control_period": 0.0}}, r"0 < control_period <= duration"),
        ({"sim": {"duration": float("nan")}}, r"duration must be finite"),
    ],
)
def test_bad_values(data, message):
    with pytest.raises(ConfigError, match=message):
        scenario_from_dict({"target": {"points": POINTS}, **data})


@pytest.mark.parametrize(
    "points, message",
    [
        (None, r"\[target\] points is required"),
        ([[2.0, 0.0, 0.1], [2.0, 0.1, 0.2]], r"at least 3 points"),
        ([[2.0, 0.0, 0.0], [2.0, 0.1, 0.1], [2.0, 0.2, 0.2]], r"collinear"),
        ([[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.5, 0.0, 0.0]], r"not coplanar"),
        ([[-1.0, 0.3, 0.2], [-1.0, -0.3, 0.25], [-1.0, 0.05, -0.3]], r"in front of the goal camera"),
        ([[2.0, 0.3], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3]], r"list of 3 numbers"),
    ],
)
def test_degenerate_targets(points, message):
    data = {"target": {} if points is None else {"points": points}}
    with pytest.raises(ConfigError, match=message):
        scenario_from_dict(data)


def test_unreadable_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read scenario"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(bad)


def test_negative_seed_is_refused():
    with pytest.raises(ConfigError, match=r"\[sim\] seed must be >= 0"):
        scenario_from_dict({"target": {"points": POINTS}, "sim": {"seed": -1}})


@pytest.mark.parametrize(
    "table, message",
    [("[controller]\nk_v = -1\n", "[controller] k_v must be a positive finite gain"), ("[sim]\nseed = -1\n", "seed")],
)
def test_out_of_bounds_values_exit_2_with_the_message(tmp_path, capsys, table, message):
    from wmr_hil.cli import main

    path = tmp_path / "bad.toml"
    path.write_text(f"[target]\npoints = {POINTS}\n{table}")
    assert main(["sim", "--scenario", str(path), "--json"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("wmr-hil sim: ") and message in err and "Traceback" not in err


def test_sim_keys_are_the_sim_settings_fields():
    import dataclasses

    from wmr_hil.closed_loop.scenario import SimSettings

    fields = {f.name for f in dataclasses.fields(SimSettings)}
    with pytest.raises(ConfigError) as err:
        scenario_from_dict({"target": {"points": POINTS}, "sim": {"nope": 1}})
    assert all(f"'{name}'" in str(err.value) for name in fields)


def test_odometry_keys_default_to_encoders_with_realistic_error():
    sim = scenario_from_dict({"target": {"points": POINTS}}).sim
    assert sim.odometry is True
    model = sim.odometry_model
    assert (model.radius_error, model.track_error, model.slip, model.slip_turn) == (0.01, 0.01, 0.005, 0.01)
    off = scenario_from_dict({"target": {"points": POINTS}, "sim": {"odometry": False, "odometry_slip": 0}}).sim
    assert off.odometry is False and off.odometry_model.slip == 0.0


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("odometry_radius_error", 0.5, r"\[sim\] odometry_radius_error must be within \+-0.2"),
        ("odometry_track_error", -0.3, r"\[sim\] odometry_track_error must be within"),
        ("odometry_slip", -0.001, r"\[sim\] odometry_slip must be in \[0, 0.1\]"),
        ("odometry_slip_turn", 1.0, r"\[sim\] odometry_slip_turn must be in"),
        ("odometry", 1, r"\[sim\] odometry must be bool"),
    ],
)
def test_odometry_keys_are_bounded(key, value, message):
    with pytest.raises(ConfigError, match=message):
        scenario_from_dict({"target": {"points": POINTS}, "sim": {key: value}})
