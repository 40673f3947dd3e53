"""One config file for ``vsplam run`` and ``vsplam sim``, and ``vsplam config``: the defaults
round trip, errors are one line that names the file and lists the valid names, a ``sim:``
section sets the simulated camera (and an option given overrides it), a ``frontend:`` section
reaches the run's resolved configuration."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pytest
import yaml

from vsplam.datasets import config_io
from vsplam.datasets.errors import ConfigError
from vsplam.datasets.log import topics
from vsplam.datasets.log.reader import LogReader
from vsplam.tools.cli import build_parser, main
from vsplam.tools.config import SECTIONS, VsplamConfig, defaults_yaml, load_config

SHORT_SIM = ("demo", "--trajectory", "circle", "--radius", "2", "--duration", "0.5")
"""A short simulated log: 0.5 s of the demo circle (16 frames at the default 30 frames/s)."""


def cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(code: int, err: str, *parts: str) -> bool:
    """Exit code 2 and one ``vsplam: error:`` line on stderr that holds every part."""
    return (
        code == 2
        and err.count("\n") == 1
        and err.startswith("vsplam: error: ")
        and all(p in err for p in parts)
    )


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def frames(log: Path) -> int:
    with LogReader(log) as r:
        return r.topics()[topics.IMAGE].message_count


# ----------------------------------------------------------------------- the defaults
def test_defaults_round_trip(tmp_path: Path, capsys) -> None:
    code, out, err = cli(capsys, "config", "--defaults")
    assert code == 0 and not err
    assert out == defaults_yaml()
    assert list(yaml.safe_load(out)) == SECTIONS.split(", ")
    path = write(tmp_path / "defaults.yaml", out)
    assert load_config(path) == VsplamConfig()
    code, checked, err = cli(capsys, "config", str(path))  # the resolved config: the same
    assert code == 0 and not err and checked == out


def test_a_file_resolves_to_its_settings_and_the_defaults(tmp_path: Path, capsys) -> None:
    path = write(
        tmp_path / "c.yaml",
        "frontend:\n  tracking:\n    fine_radius: 7.5\n"
        "backend:\n  kernel: cauchy\n"
        "sim:\n  render:\n    mip_bias: -0.5\n",  # signed: a negative bias sharpens
    )
    cfg = load_config(path)
    assert cfg.frontend.tracking.fine_radius == 7.5 and cfg.backend.kernel == "cauchy"
    assert cfg.sim.render.mip_bias == -0.5
    assert cfg.planning == VsplamConfig().planning
    code, out, _ = cli(capsys, "config", str(path))
    assert code == 0 and VsplamConfig.from_dict(yaml.safe_load(out)) == cfg
    assert load_config(write(tmp_path / "empty.yaml", "")) == VsplamConfig()
    assert load_config(write(tmp_path / "nulls.yaml", "sim:\n  render:\n")) == VsplamConfig()


def test_ranges_and_signed_fields_name_real_settings() -> None:
    """Every RANGES entry is a numeric setting whose default it admits; every signed field
    exists in some section."""
    plain = VsplamConfig().to_dict()
    names: set[str] = set()

    def walk(d: dict, where: str) -> None:
        for k, v in d.items():
            names.add(k)
            if isinstance(v, dict):
                walk(v, f"{where}.{k}")
            elif f"{where}.{k}".lstrip(".") in config_io.RANGES:
                assert v in config_io.RANGES[f"{where}.{k}".lstrip(".")], (where, k)

    walk(plain, "")
    for dotted in config_io.RANGES:
        value = plain
        for part in dotted.split("."):
            value = value[part]
        assert isinstance(value, int | float) and not isinstance(value, bool), dotted
    assert config_io.SIGNED_FIELDS <= names


# --------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("text", "parts"),
    [
        ("frontends: {}\n", ("unknown sections frontends", f"valid: {SECTIONS}")),
        (
            "frontend:\n  tracking:\n    fine_radiuss: 3\n",
            (
                "frontend.tracking: unknown keys fine_radiuss",
                "valid: max_zssd_per_pixel, ",
                "fine_radius,",
            ),
        ),
        (
            "sim:\n  frame_rate: 10\n",
            ("sim: unknown keys frame_rate", "valid: fps, image_format, jpeg_quality, "),
        ),
        ("sim:\n  fps: fast\n", ("sim.fps: expected float, got 'fast'",)),
        ("sim:\n  fps: 0\n", ("sim.fps: must be in (0, 1e9], got 0",)),
        ("sim:\n  jpeg_quality: 101\n", ("sim.jpeg_quality: must be in [0, 100], got 101",)),
        ("sim:\n  write_depth: 1\n", ("sim.write_depth: expected true or false",)),
        ("sim:\n  image_format: 5\n", ("sim.image_format: expected a string, got 5",)),
        ("sim:\n  image_format: gif\n", ("sim: image format must be one of",)),
        ("sim:\n  render: 3\n", ("sim.render: expected a mapping, got int",)),
        ("frontend:\n  tracking:\n    fine_radius: -1\n", ("fine_radius: must be >= 0",)),
        ("frontend:\n  reloc:\n    sbi_size: [1, 2, 3]\n", ("sbi_size: expected 2 numbers",)),
        ("backend:\n  kernel: squared\n", ("backend.kernel must be one of",)),
        ("- frontend\n", ("a config is a YAML mapping of sections",)),
        ("frontend: [1, 2\nsim: {}\n", ("not valid YAML", "line 2")),
    ],
)
def test_bad_files_are_one_line_errors(tmp_path: Path, capsys, text: str, parts) -> None:
    path = write(tmp_path / "bad.yaml", text)
    code, out, err = cli(capsys, "config", str(path))
    assert one_line_error(code, err, f"{path}: ", *parts), err
    assert not out


def test_run_and_sim_refuse_a_bad_file_before_any_work(tmp_path: Path, capsys) -> None:
    """Both commands read the whole file: a section the command does not use is checked too."""
    bad_key = write(tmp_path / "key.yaml", "frontend:\n  seeds: 1\n")
    bad_section = write(tmp_path / "section.yaml", "simulator:\n  fps: 10\n")
    out = tmp_path / "out.mcap"
    for path, parts in (
        (bad_key, ("frontend: unknown keys seeds", "valid: features, tracking, init,")),
        (bad_section, ("unknown sections simulator", f"valid: {SECTIONS}")),
    ):
        code, _, err = cli(capsys, "sim", *SHORT_SIM, "-o", str(out), "--config", str(path))
        assert one_line_error(code, err, str(path), *parts), err
        code, _, err = cli(capsys, "run", "in.mcap", "-o", str(out), "--config", str(path))
        assert one_line_error(code, err, str(path), *parts), err
    assert not out.exists()


def test_missing_unreadable_and_folder_files_are_named(tmp_path: Path, capsys) -> None:
    missing = tmp_path / "nope.yaml"
    code, _, err = cli(capsys, "config", str(missing))
    assert one_line_error(code, err, f"{missing}: cannot read config")
    code, _, err = cli(capsys, "config", str(tmp_path))
    assert one_line_error(code, err, f"{tmp_path}: config is a folder")
    binary = tmp_path / "b.yaml"
    binary.write_bytes(b"sim:\0\xff")
    code, _, err = cli(capsys, "config", str(binary))
    assert one_line_error(code, err, f"{binary}: config is binary")
    code, _, err = cli(capsys, "config")
    assert one_line_error(code, err, "needs FILE")
    code, _, err = cli(capsys, "config", str(missing), "--defaults")
    assert one_line_error(code, err, "not both")


# ----------------------------------------------------------------- vsplam sim --config
def test_sim_section_sets_the_frame_rate_and_an_option_overrides_it(tmp_path: Path, capsys) -> None:
    config = write(tmp_path / "c.yaml", "sim:\n  fps: 10\n  image_format: png\n")
    out = tmp_path / "s.mcap"
    code, text, err = cli(capsys, "sim", *SHORT_SIM, "-o", str(out), "--config", str(config))
    assert code == 0, err
    assert "6 frames" in text and frames(out) == 6  # 0.5 s at 10 frames/s
    with LogReader(out) as r:
        first = next(iter(r.messages([topics.IMAGE])))
        assert first.message.format == "png"
    code, text, err = cli(
        capsys,
        "sim",
        *SHORT_SIM,
        "-o",
        str(out),
        "--overwrite",
        "--config",
        str(config),
        "--fps",
        "20",
        "--image-format",
        "raw",
    )
    assert code == 0, err
    assert frames(out) == 11  # the option's 20 frames/s, not the file's 10
    with LogReader(out) as r:
        assert next(iter(r.messages([topics.IMAGE]))).message.encoding in ("mono8", "bgr8")


def test_sim_without_a_file_is_the_simconfig_default() -> None:
    """No file and no option: exactly SimConfig() (the output of ``vsplam sim --demo``
    unchanged); every option of CONFIG_OPTIONS defaults to None and names a real field."""
    from vsplam.datasets.sim.simulate import SimConfig
    from vsplam.tools.cli import sim

    args = build_parser().parse_args(["sim", "--demo"])
    assert sim._config(args) == SimConfig()
    for dest, name in sim.CONFIG_OPTIONS.items():
        assert getattr(args, dest) is None, dest
        sim._field(SimConfig(), name)  # exists
    args = build_parser().parse_args(["sim", "--demo", "--noise", "2", "--no-depth"])
    assert sim._config(args) == dataclasses.replace(
        SimConfig(),
        write_depth=False,
        render=dataclasses.replace(SimConfig().render, noise_sigma=2.0),
    )


def test_sim_help_states_the_dataclass_defaults(capsys) -> None:
    from vsplam.datasets.sim.simulate import SimConfig

    assert main(["sim", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert f"(default: {SimConfig().fps}, or the config file's sim.fps)" in text
    assert (
        f"(default: {SimConfig().render.noise_sigma}, or the config file's sim.render.noise_sigma)"
        in text
    )
    assert "(default: false, or the config file's sim.write_depth)" in text


# ----------------------------------------------------------------- vsplam run --config
@pytest.fixture(scope="module")
def short_log(tmp_path_factory) -> Path:
    log = tmp_path_factory.mktemp("cfg") / "sim.mcap"
    assert main(["sim", *SHORT_SIM, "--fps", "10", "-o", str(log)]) == 0
    return log


def _resolved(run_log: Path) -> dict:
    with LogReader(run_log) as r:
        return yaml.safe_load(r.metadata[topics.METADATA_CONFIG]["yaml"])


def test_frontend_section_reaches_the_runs_resolved_config(
    tmp_path: Path, capsys, short_log: Path
) -> None:
    config = write(
        tmp_path / "c.yaml",
        "frontend:\n  tracking:\n    fine_radius: 7.5\n"
        "sim:\n  fps: 5\n"  # other sections are allowed (run ignores them)
        "planning:\n  robot_radius: 0.3\n",
    )
    out = tmp_path / "r.mcap"
    argv = ["run", str(short_log), "-o", str(out), "--max-frames", "3", "--no-ba"]
    code, _, err = cli(capsys, *argv, "--config", str(config))
    assert code == 0, err
    resolved = _resolved(out)
    assert resolved["tracking"]["fine_radius"] == 7.5
    assert resolved == {
        **yaml.safe_load(defaults_yaml())["frontend"],
        "tracking": resolved["tracking"],
    }
    code, _, err = cli(capsys, *argv, "--overwrite")  # no file: the defaults' YAML exactly
    assert code == 0, err
    with LogReader(out) as r:
        assert r.metadata[topics.METADATA_CONFIG]["yaml"] == VsplamConfig().frontend.to_yaml()


def test_run_options_change_only_their_backend_setting(tmp_path: Path) -> None:
    from vsplam.tools.cli.run import _backend

    cfg = load_config(write(tmp_path / "c.yaml", "backend:\n  covariance: true\n")).backend
    args = argparse.Namespace(no_ba=False, refine_intrinsics="focal", covariance=False)
    backend = _backend(args, cfg)
    assert backend.config.covariance and backend.config.refine_intrinsics == "focal"
    args = argparse.Namespace(no_ba=False, refine_intrinsics=None, covariance=False)
    assert _backend(args, cfg).config == cfg


def test_from_dict_checks_without_a_file() -> None:
    with pytest.raises(ConfigError, match=r"sim\.render\.background: must be in \[0, 255\]"):
        VsplamConfig.from_dict({"sim": {"render": {"background": 256}}})
    with pytest.raises(ConfigError, match=r"^unknown sections 1, x; valid: "):
        VsplamConfig.from_dict({1: {}, "x": {}})


def test_the_config_file_is_an_input_no_output_may_replace(
    tmp_path: Path, capsys, short_log: Path
) -> None:
    config = write(tmp_path / "c.yaml", "sim:\n  fps: 10\n")
    before = config.read_bytes()
    for argv in (
        ["sim", *SHORT_SIM, "-o", str(config)],
        ["sim", *SHORT_SIM, "-o", str(tmp_path / "s.mcap"), "--save-world", str(config)],
        ["run", str(short_log), "-o", str(config), "--max-frames", "2", "--no-ba"],
    ):
        code, _, err = cli(capsys, *argv, "--config", str(config), "--overwrite")
        assert one_line_error(code, err, str(config), "must differ from the input"), err
    assert config.read_bytes() == before
