"""One vsplam config file: a YAML mapping with up to five sections.

=============  =============================================  ==========================
section        settings of                                    read by
=============  =============================================  ==========================
frontend       the tracker and mapper (FrontendConfig)        run, plan, experiment
backend        bundle adjustment (BAConfig)                   run, experiment
planning       the planners and the robot (PlanningConfig)    plan, experiment
sim            the simulated camera (SimConfig)               sim, plan (its fps)
experiment     the Table I experiment (ExperimentConfig)      experiment
=============  =============================================  ==========================

Every section and key is optional; what a file leaves out keeps its default. A command reads
its sections and checks the whole file: unknown sections and keys are errors that list the
valid ones, and every value goes through :func:`vsplam.datasets.config_io.from_dict` (types,
bounds, ranges) and its section's own checks. ``vsplam config --defaults`` prints the whole
default file, which :func:`load_config` reads back unchanged; docs/config.md has the rest.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from vsplam.backend.config import BAConfig
from vsplam.datasets.config_io import from_dict, to_plain
from vsplam.datasets.errors import ConfigError, VsplamError
from vsplam.datasets.sim.simulate import SimConfig
from vsplam.datasets.textfile import read_text
from vsplam.frontend.config import FrontendConfig
from vsplam.planning.config import PlanningConfig
from vsplam.tools.experiment.config import ExperimentConfig


@dataclass(frozen=True)
class VsplamConfig:
    """Every setting of vsplam, one section per part (see the module's table)."""

    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    backend: BAConfig = field(default_factory=BAConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (dicts, lists, numbers, strings) with one key per section."""
        return to_plain(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    @staticmethod
    def from_dict(d: Any, source: str | Path | None = None) -> VsplamConfig:
        """The config of a mapping of sections; unknown sections or keys, and values a section
        refuses, are a :class:`ConfigError` naming ``source``."""
        where = f"{source}: " if source is not None else ""
        if not isinstance(d, dict):
            raise ConfigError(f"{where}a config is a YAML mapping of sections ({SECTIONS})")
        unknown = set(d) - set(_SECTION_CLASSES)
        if unknown:
            names = ", ".join(sorted(map(str, unknown)))
            raise ConfigError(f"{where}unknown sections {names}; valid: {SECTIONS}")
        kwargs = {}
        for name, cls in _SECTION_CLASSES.items():
            if name not in d:
                continue
            try:
                kwargs[name] = from_dict(cls, d[name], name)
            except ConfigError as exc:
                raise ConfigError(f"{where}{exc}") from None
            except VsplamError as exc:  # a section's own checks (InputError)
                problem = getattr(exc, "problem", str(exc))
                raise ConfigError(f"{where}{name}: {problem}") from None
        return VsplamConfig(**kwargs)


_SECTION_CLASSES: dict[str, type] = {
    f.name: type(getattr(VsplamConfig(), f.name)) for f in dataclasses.fields(VsplamConfig)
}
SECTIONS = ", ".join(_SECTION_CLASSES)
"""The section names, in the order of the default file."""


def load_config(path: str | Path | None) -> VsplamConfig:
    """The config of a YAML file (see the module's table); the defaults without one. A file
    that cannot be read, is not YAML, or holds an unknown section or key or a bad value is a
    one-line :class:`~vsplam.datasets.errors.VsplamError` naming it."""
    if path is None:
        return VsplamConfig()
    text = read_text(path, "config")
    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({_yaml_problem(exc)})") from None
    return VsplamConfig.from_dict({} if d is None else d, path)


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """One line of a YAML error: its problem and where (``line L, column C``)."""
    problem = getattr(exc, "problem", None)
    mark = getattr(exc, "problem_mark", None)
    if problem and mark is not None:
        return f"{problem} at line {mark.line + 1}, column {mark.column + 1}"
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def defaults_yaml() -> str:
    """The whole default config file."""
    return VsplamConfig().to_yaml()
