"""A task's dotted parameters turned into configurations: `pipeline.*` (core.PipelineConfig
and its parameter objects), `detect.preset` ("default" or "paper": the configuration that
`pipeline.*` changes), `trial.*` (sim.trial.TrialConfig) and `detect.*` for the kinds that
take them; SpecError, with the sentence that says why, for a name or value that does not
fit. Shared by the sweep's specs and the benchmarks' own tasks."""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["DETECT_FIELDS", "SpecError", "configure", "replace_field"]

DETECT_FIELDS = ("scene", "flow", "frames", "preset")


class SpecError(ValueError):
    """A sweep specification that cannot run, with the sentence that says why."""


def configure(kind: str, params: dict[str, Any], trial: Any = None):
    """(pipeline, trial, detect): the preset's PipelineConfig with `pipeline.*` applied,
    `trial` (a TrialConfig, for "suction") with `trial.*` applied, and the `detect.*`
    values over their defaults (for "detect")."""
    from core import PipelineConfig
    from core.pipeline import PRESETS

    preset = params.get("detect.preset", "default")
    if preset not in PRESETS:
        raise SpecError(f"detect.preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    pipeline = PipelineConfig.preset(preset)
    detect = {"scene": "channel", "flow": None, "frames": 61, "preset": preset}
    for name, value in params.items():
        head, _, rest = name.partition(".")
        if head == "pipeline" and rest:
            pipeline = replace_field(pipeline, rest.split("."), value, name)
        elif head == "trial" and rest and kind == "suction":
            trial = replace_field(trial, rest.split("."), value, name)
        elif head == "detect" and rest in DETECT_FIELDS and kind == "detect":
            detect[rest] = value
        else:
            allowed = "trial.*, pipeline.*" if kind == "suction" else \
                "pipeline.*, " + ", ".join(f"detect.{f}" for f in DETECT_FIELDS)
            raise SpecError(f"{name!r} is not a {kind} parameter; name {allowed}")
    return pipeline, trial, detect


def replace_field(obj: Any, path: list[str], value: Any, where: str) -> Any:
    """obj with the field at `path` (nested dataclasses) set to value."""
    if not dataclasses.is_dataclass(obj):
        raise SpecError(f"{where}: {type(obj).__name__} has no fields")
    names = [f.name for f in dataclasses.fields(obj)]
    if path[0] not in names:
        raise SpecError(f"{where}: {type(obj).__name__} has no field {path[0]!r}; "
                        f"it has {', '.join(names)}")
    current = getattr(obj, path[0])
    if len(path) > 1:
        value = replace_field(current, path[1:], value, where)
    elif isinstance(current, tuple) and isinstance(value, list):
        value = tuple(value)
    try:
        return dataclasses.replace(obj, **{path[0]: value})
    except (TypeError, ValueError) as error:
        raise SpecError(f"{where} = {value!r}: {error}") from None
