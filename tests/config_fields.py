"""Reading a nested learner config in tests: the values of every field, at any depth, that a
predicate picks (IRIS nests its value BCQ's config, every learner its encoder's)."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable


def nested_values(config, pick: Callable[[str, Any], bool]) -> list:
    """Each field value of `config` for which `pick(name, value)` holds, depth first; a nested
    config dataclass that is not picked is searched in turn."""
    found = []
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if pick(field.name, value):
            found.append(value)
        elif dataclasses.is_dataclass(value) and not isinstance(value, type):
            found += nested_values(value, pick)
    return found
