"""Resolution of a scene: layers of raw values (a scene file, the ``-o`` overrides,
sections given in Python) -> the sections' parameter objects and their problems.

Later layers override earlier ones key by key; :class:`_Resolver` collects every
layer, then builds each section of :mod:`cortexwarp.scene_schema`, collecting
every problem as one line. :func:`_parse_overrides` turns ``-o KEY=VALUE``
strings (or a ``{"section.key": value}`` dict) into one such layer.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import tomllib
from collections.abc import Mapping
from typing import Any

from .scene_schema import _INTEGRATORS, _OPTIONAL, _SECTIONS, SolverParams, _raw, _top_sections
from .scene_validate import _PHANTOM, _Invalid, _is_real, _is_required, _Origin, _show


def _unknown(name: str, valid: list[str], what: str) -> str:
    close = difflib.get_close_matches(name, valid, n=1)
    if close:
        return f'unknown {what}; did you mean "{close[0]}"?'
    return f"unknown {what}; valid: " + ", ".join(valid)


class _Resolver:
    """Collects the values of every layer, then builds the sections and their problems."""

    def __init__(self) -> None:
        self.entries: dict[str, tuple[Any, _Origin]] = {}
        self.history: dict[str, list[tuple[Any, _Origin]]] = {}
        self.tables: dict[str, list[_Origin]] = {}
        self.problems: list[str] = []
        self.layers: list[_Origin] = []

    def add(self, data: Mapping[str, Any], origin: _Origin) -> None:
        """Add one layer: a nested mapping {section: {key: value}}."""
        self.layers.append(origin)
        top = _top_sections()
        for name, table in data.items():
            if name not in top:
                self.problems.append(origin.problem(name, _unknown(name, top, "section")))
            else:
                self._add_table(name, table, origin)

    def _add_table(self, section: str, table: Any, origin: _Origin) -> None:
        if origin.library and isinstance(table, _SECTIONS[section]):
            table = _raw(table, section)
        if not isinstance(table, Mapping):
            self.problems.append(origin.problem(section, f"must be a table ([{section}]), got {_show(table)}"))
            return
        self.tables.setdefault(section, []).append(origin)
        keys = [f.name for f in dataclasses.fields(_SECTIONS[section])]
        for key, value in table.items():
            dotted = f"{section}.{key}"
            if dotted in _SECTIONS:
                self._add_table(dotted, value, origin)
            elif key in keys:
                self.entries[dotted] = (value, origin)
                self.history.setdefault(dotted, []).append((value, origin))
            else:
                self.problems.append(origin.problem(dotted, _unknown(key, keys, "key")))

    def set_aside_phantom(self) -> None:
        """With a file as mesh source, drop [mesh.phantom] given before that source
        (an override replacing the phantom); [mesh.phantom] given with or after it is a problem."""
        if "mesh.source" not in self.entries:
            return
        source, source_origin = self.entries["mesh.source"]
        if not isinstance(source, (str, os.PathLike)) or source == _PHANTOM:
            return
        later = [o for o in self.tables.get("mesh.phantom", []) if o.index >= source_origin.index]
        if later:
            self.problems.append(
                later[0].problem(
                    "mesh.phantom",
                    f'only valid with mesh.source = "{_PHANTOM}", but mesh.source is the file {_show(os.fspath(source))}; '
                    "remove the phantom options",
                )
            )
        self.tables.pop("mesh.phantom", None)
        for dotted in [d for d in self.entries if d.startswith("mesh.phantom.")]:
            del self.entries[dotted]

    def set_aside_default_beta(self) -> None:
        """Drop a beta that is the default of its integrator when a later layer sets the
        integrator (``-o solver.integrator=...`` on a file that spells the default beta out),
        so that beta follows the integrator; any other beta is kept and checked."""
        if "solver.beta" not in self.entries or "solver.integrator" not in self.entries:
            return
        beta, beta_origin = self.entries["solver.beta"]
        if self.entries["solver.integrator"][1].index <= beta_origin.index:
            return
        earlier = [value for value, origin in self.history["solver.integrator"] if origin.index <= beta_origin.index]
        name = earlier[-1] if earlier else SolverParams.integrator
        integrator = _INTEGRATORS.get(name) if isinstance(name, str) else None
        if integrator is not None and _is_real(beta) and beta == integrator.default_beta:
            del self.entries["solver.beta"]

    def build(self, section: str) -> Any:
        """The parameter object of ``section``: given values checked, defaults for the rest;
        None for an optional section not given, or one whose required keys are missing."""
        if section in _OPTIONAL and section not in self.tables:
            return None
        cls = _SECTIONS[section]
        values: dict[str, Any] = {}
        before = len(self.problems)
        missing = False
        for f in dataclasses.fields(cls):
            dotted = f"{section}.{f.name}"
            if dotted in _SECTIONS:
                values[f.name] = self.build(dotted)
            elif dotted in self.entries:
                value, origin = self.entries[dotted]
                try:
                    values[f.name] = f.metadata["check"].check(value, origin)
                except _Invalid as e:
                    self.problems.append(origin.problem(dotted, str(e)))
                    missing |= _is_required(f)
            elif _is_required(f):
                self.problems.append(self.origin_of(dotted).problem(dotted, f"required: give {f.metadata['check'].describe()}"))
                missing = True
        if missing:
            return None
        params = cls(**values)
        if len(self.problems) == before and hasattr(params, "_cross_check"):

            def given(key: str) -> Any:
                return self.entries.get(f"{section}.{key}", (getattr(params, key),))[0]

            for key, message in params._cross_check(given):
                dotted = f"{section}.{key}" if key else section
                self.problems.append(self.origin_of(dotted).problem(dotted, message))
        return params

    def origin_of(self, dotted: str) -> _Origin:
        """Origin of a key: where it was given, else where its section was last given, else the last layer."""
        if dotted in self.entries:
            return self.entries[dotted][1]
        return self.tables.get(dotted.rsplit(".", 1)[0], self.layers)[-1]


def _parse_overrides(overrides: Any) -> tuple[dict[str, Any], list[str]]:
    """Overrides as one nested layer, and the problems of their syntax.

    ``overrides`` is a mapping {"section.key": value} (values used as given) or
    a sequence of ``"section.key=value"`` strings (value parsed as TOML, else
    taken as a string).
    """
    if isinstance(overrides, Mapping):
        items = [(str(k), v) for k, v in overrides.items()]
        problems: list[str] = []
    elif isinstance(overrides, (list, tuple)) and all(isinstance(o, str) for o in overrides):
        items, problems = [], []
        for text in overrides:
            key, sep, value = text.partition("=")
            if not sep:
                problems.append(f"-o {text.strip()}: expected KEY=VALUE, e.g. -o model.growth_rate=0.004")
            else:
                items.append((key.strip(), _parse_value(value.strip())))
    else:
        raise TypeError("overrides must be a dict {'section.key': value} or a list of 'section.key=value' strings")
    layer: dict[str, Any] = {}
    for key, value in items:
        parts = key.split(".")
        if len(parts) < 2 or not all(parts):
            problems.append(f"-o {key}: expected a dotted key section.key, e.g. model.growth_rate")
            continue
        table = layer
        for part in parts[:-1]:
            if not isinstance(table.get(part), dict):
                table[part] = {}
            table = table[part]
        table[parts[-1]] = value
    return layer, problems


def _parse_value(text: str) -> Any:
    """A command-line value as a TOML value (number, inf, string, list, ...), else the raw text."""
    try:
        parsed = tomllib.loads("v = " + text)
    except tomllib.TOMLDecodeError:
        return text
    return parsed["v"] if len(parsed) == 1 else text
