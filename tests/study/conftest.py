"""Fixtures shared by the study tests."""

from __future__ import annotations

from collections.abc import Callable
from types import ModuleType
from typing import Any

import pytest

from sim.study import StudyConfig

#: ``record(module)``: wrap ``module.run_study`` so that every config it flies is kept, in
#: order, in the list returned; the studies still fly.
RecordStudies = Callable[[ModuleType], list[StudyConfig]]


@pytest.fixture
def record_run_study(monkeypatch: pytest.MonkeyPatch) -> RecordStudies:
    """A :data:`RecordStudies` whose wrappers are undone after the test."""

    def record(module: ModuleType) -> list[StudyConfig]:
        flown: list[StudyConfig] = []
        real = module.run_study

        def recording(config: StudyConfig, *args: Any, **kwargs: Any) -> Any:
            flown.append(config)
            return real(config, *args, **kwargs)

        monkeypatch.setattr(module, "run_study", recording)
        return flown

    return record
