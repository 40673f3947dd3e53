"""One vsplam config file: a YAML mapping with up to five sections.

=============  =============================================  ==========================
section        settings of                                    read by
=============  =============================================  ==========================
frontend       the tracker and mapper (FrontendConfig)        run, experiment
backend        bundle adjustment (BAConfig)                   run, experiment
planning       the planners and the robot (PlanningConfig)    plan, experiment
sim            the simulated camera (SimConfig)               sim
experiment     the Table I experiment (ExperimentConfig)      experiment
=============  =============================================  ==========================

Every section and key is optional; what a file leaves out keeps its default. Unknown sections
and keys are errors that list the valid ones. ``vsplam config --defaults`` prints the whole
default file.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from vsplam.backend.config import BAConfig
from vsplam.datasets.errors import ConfigError, VsplamError
from vsplam.datasets.sim.simulate import SimConfig
from vsplam.datasets.textfile import read_text
from vsplam.frontend.config import FrontendConfig, _build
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
        return {
            f.name: _plain(dataclasses.asdict(getattr(self, f.name)))
            for f in dataclasses.fields(self)
        }

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    @staticmethod
    def from_dict(d: dict[str, Any], source: str | Path | None = None) -> VsplamConfig:
        """The config of a mapping of sections; unknown sections or keys, and values a section
        refuses, are a :class:`ConfigError` naming ``source``."""
        where = f"{source}: " if source is not None else ""
        if not isinstance(d, dict):
            raise ConfigError(f"{where}a config is a YAML mapping of sections ({_sections()})")
        unknown = set(d) - {f.name for f in dataclasses.fields(VsplamConfig)}
        if unknown:
            raise ConfigError(f"{where}unknown sections {sorted(unknown)}; valid: {_sections()}")
        kwargs = {}
        for f in dataclasses.fields(VsplamConfig):
            if f.name not in d:
                continue
            cls = type(getattr(VsplamConfig(), f.name))
            try:
                kwargs[f.name] = _build(cls, d[f.name] or {}, f.name)
            except ConfigError as exc:
                raise ConfigError(f"{where}{exc}") from None
            except VsplamError as exc:  # a section's own checks (InputError)
                problem = getattr(exc, "problem", str(exc))
                raise ConfigError(f"{where}{f.name}: {problem}") from None
        return VsplamConfig(**kwargs)


def _plain(v: Any) -> Any:
    """Dicts, lists, numbers and strings of a dataclass's ``asdict`` (enums by value)."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    if isinstance(v, enum.Enum):
        return v.value
    return v


def _sections() -> str:
    return ", ".join(f.name for f in dataclasses.fields(VsplamConfig))


def load_config(path: str | Path | None) -> VsplamConfig:
    """The config of a YAML file (see the module's table); the defaults without one."""
    if path is None:
        return VsplamConfig()
    text = read_text(path, "config")
    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    return VsplamConfig.from_dict({} if d is None else d, path)


def defaults_yaml() -> str:
    """The whole default config file."""
    return VsplamConfig().to_yaml()
