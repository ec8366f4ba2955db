"""Configuration (YAML in/out, overrides) and the CLI entry points."""

from __future__ import annotations

import subprocess
import sys

import pytest
import typer.main
import yaml
from typer.testing import CliRunner

from uplam.cli import app
from uplam.config import ConfigError, UplamConfig, load_config


def test_defaults_follow_spec():
    cfg = UplamConfig()
    assert cfg.mapping.resolution_m == 0.10
    assert cfg.association.max_range_m == 40.0
    assert (cfg.landmarks.mad_factor, cfg.landmarks.min_points, cfg.landmarks.track_radius_m) == (
        1.5,
        10,
        0.5,
    )
    assert (
        cfg.localization.num_particles,
        cfg.localization.regularizer_r,
        cfg.localization.top_fraction,
    ) == (100, 10.0, 0.2)
    assert cfg.odometry.relative_sigma == 0.25
    assert cfg.taxonomy().names == ("drivable", "marking", "sign", "light")


def test_yaml_round_trip(tmp_path):
    cfg = UplamConfig().with_overrides(
        ["mapping.resolution_m=0.2", "localization.weight_metric=cosine"]
    )
    path = tmp_path / "c.yaml"
    cfg.save_yaml(path)
    assert UplamConfig.from_yaml(path) == cfg
    assert load_config(path, ["odometry.seed=7"]).odometry.seed == 7


@pytest.mark.parametrize(
    "override", ["mapping.nope=1", "nosection.x=1", "mapping.resolution_m=-1", "missing-equals"]
)
def test_bad_overrides_raise(override):
    with pytest.raises(ConfigError):
        UplamConfig().with_overrides([override])


def test_validation_errors_name_each_field_and_value():
    with pytest.raises(ConfigError) as info:
        UplamConfig().with_overrides(["mapping.method=foo", "localization.num_particles=abc"])
    message = str(info.value)
    assert message.startswith("overrides: mapping.method: Input should be 'evidential'")
    assert "(got 'foo')" in message and "localization.num_particles:" in message
    assert "(got 'abc')" in message and "errors.pydantic.dev" not in message


def test_unknown_key_in_file_is_an_error(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("mapping:\n  resolutoin_m: 0.2\n")
    with pytest.raises(ConfigError, match="resolutoin_m"):
        UplamConfig.from_yaml(p)
    p.write_text("[1, 2]\n")
    with pytest.raises(ConfigError, match="mapping"):
        UplamConfig.from_yaml(p)


def test_cli_version_and_config_dump(tmp_path):
    runner = CliRunner()
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and "core" in result.output
    result = runner.invoke(app, ["config", "dump", "--set", "odometry.seed=3"])
    assert result.exit_code == 0
    assert yaml.safe_load(result.output)["odometry"]["seed"] == 3
    out = tmp_path / "cfg.yaml"
    assert runner.invoke(app, ["config", "dump", "--out", str(out)]).exit_code == 0
    assert UplamConfig.from_yaml(out) == UplamConfig()
    bad = runner.invoke(app, ["config", "dump", "--set", "mapping.x=1"])
    assert bad.exit_code == 2
    folder = runner.invoke(app, ["config", "dump", "--out", str(tmp_path)])
    assert folder.exit_code == 2 and "is a folder, expected a file path" in folder.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cfg.yaml"]  # no temporary left


def test_console_script_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "uplam", "--version"], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("uplam ")


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("mapping.resolution_m=.inf", "finite"),
        ("localization.seed=-1", "greater than or equal to 0"),
        ("evaluation.seeds=[0, -2]", "greater than or equal to 0"),
        ("localization.num_particles=true", "not a boolean"),
        ("evaluation.seeds=[true, 2]", "not booleans"),
        ("localization.init_offset=[true, 0, 0]", "not booleans"),
    ],
)
def test_overrides_that_would_fail_later_are_refused(override, match):
    with pytest.raises(ConfigError, match=match):
        UplamConfig().with_overrides([override])


def test_text_fields_keep_number_like_text():
    cfg = UplamConfig().with_overrides(["simulation.camera.name=123"])
    assert cfg.simulation.camera.name == "123"


def test_key_given_twice_in_a_file_is_refused(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("mapping:\n  resolution_m: 0.2\nmapping:\n  resolution_m: 0.3\n")
    with pytest.raises(ConfigError, match="given twice"):
        load_config(path, [])


def test_config_that_is_a_folder_or_binary_is_a_clear_error(tmp_path):
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\xff\xfe\x00")
    for path, match in ((tmp_path, "is a folder"), (binary, "not a UTF-8 text file")):
        with pytest.raises(ConfigError, match=match):
            load_config(path, [])
        result = CliRunner().invoke(app, ["config", "dump", "--config", str(path)])
        assert result.exit_code == 2 and "error:" in result.output
        assert "Traceback" not in result.output


def test_command_help_paragraphs_wrap_at_the_terminal_width():
    # typer's rich help keeps a docstring's line breaks; each paragraph is one line so that
    # a narrow terminal does not show the source's breaks between rich's own
    root = typer.main.get_command(app)
    for name in ("simulate", "localize", "map", "demo", "train", "infer"):
        text = root.commands[name].help
        assert text and "\n" not in text.replace("\n\n", ""), name
    result = CliRunner().invoke(app, ["map", "--help"], env={"COLUMNS": "80"}, terminal_width=80)
    assert result.exit_code == 0
    assert "landmarks.csv, frames.csv" in " ".join(result.output.split())
