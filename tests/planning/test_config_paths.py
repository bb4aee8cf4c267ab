"""PlannerConfig fields by dotted path (planning.config_paths): values set, read and parsed as the field's type,
errors naming the path; the differences of a config from a base as paths; tuned parameters saved and read back
into any base config, with errors naming the file and the parameter."""

import json

import pytest

from omega_jax.planning import config_paths as C
from omega_jax.planning.planner import PlannerConfig

BASE = PlannerConfig()


def test_paths_set_read_and_parse_values():
    assert C.with_value(BASE, "optimizer.lambda_smooth", "2").solver.lambda_smooth == 2.0
    assert C.with_value(BASE, "search.w_time", 5).astar.w_time == 5.0
    assert C.with_value(BASE, "topo_segments", "2").topo_segments == 2
    assert C.with_value(BASE, "retry_other_init", "false").retry_other_init is False
    assert C.with_value(BASE, "init_from_guide", True).init_from_guide is True
    assert C.config_value(BASE, "solver.lambda_collision") == BASE.solver.lambda_collision
    assert C.parse_value(BASE, "clearance", "0.25") == 0.25


@pytest.mark.parametrize("path, value, message", [
    ("optimizer.lambda_smoth", 1, "solver has no field 'lambda_smoth'"),
    ("nonsense", 1, "PlannerConfig has no field 'nonsense'"),
    ("solver.v_max", 1, "set the robot limit v_max at the top level"),
    ("solver", 1, "names a group of fields"),
    ("clearance", "a", "clearance='a': not a float"),
    ("clearance", None, "clearance=None: not a float"),
    ("retry_other_init", "maybe", "not a bool"),
])
def test_bad_paths_and_values_name_themselves(path, value, message):
    with pytest.raises(ValueError, match=message):
        C.with_value(BASE, path, value)


def test_changed_values_rebuild_the_config_from_its_base():
    config = PlannerConfig(robot_radius=0.35, v_max=1.5, init_from_guide=True)
    config = C.with_value(C.with_value(config, "solver.lambda_smooth", 2.0), "astar.w_time", 3.0)
    changed = C.changed_values(config)
    assert changed == {"v_max": 1.5, "robot_radius": 0.35, "init_from_guide": True, "astar.w_time": 3.0,
                       "solver.lambda_smooth": 2.0}
    rebuilt = BASE
    for path, value in changed.items():
        rebuilt = C.with_value(rebuilt, path, value)
    assert rebuilt == config and C.changed_values(BASE) == {}


def test_tuned_parameters_round_trip(tmp_path):
    values = {"solver.lambda_smooth": 2.0, "solver.lambda_collision": 0.25}
    path = C.save_tuned(tmp_path / "tuned.json", values, {"commit": "x"})
    assert json.loads(path.read_text()) == {"planner_params": values, "meta": {"commit": "x"}}
    config = C.load_tuned(path, BASE)
    assert config.solver.lambda_smooth == 2.0 and config.solver.lambda_collision == 0.25
    assert C.load_tuned(path, PlannerConfig(clearance=0.4)).clearance == 0.4  # any base config


@pytest.mark.parametrize("text, message", [
    (json.dumps({"planner_params": {"solver.lambda_smoth": 1.0}}), "bad.json: solver.lambda_smoth: solver has no field"),
    (json.dumps({"planner_params": {"clearance": "wide"}}), "bad.json: clearance='wide': not a float"),
    (json.dumps({"planner_params": [1.0]}), "bad.json: not a tuned-parameters file"),
    ("{}", "bad.json: not a tuned-parameters file"),
    ("{not json", "bad.json: not a tuned-parameters file"),
])
def test_bad_tuned_files_name_the_file_and_the_parameter(tmp_path, text, message):
    (tmp_path / "bad.json").write_text(text)
    with pytest.raises(ValueError, match=message):
        C.load_tuned(tmp_path / "bad.json")


def test_a_missing_tuned_file_is_named(tmp_path):
    with pytest.raises(ValueError, match="missing.json: cannot read"):
        C.load_tuned(tmp_path / "missing.json")
