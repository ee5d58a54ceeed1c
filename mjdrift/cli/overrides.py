"""Parameter overrides: change single values of ``params.toml`` without editing the packaged file.

An *overlay* is the nested dict ``{section: {key: value}}`` that
:func:`mjdrift.params.load_params` merges onto the packaged values before validating them
(``load_params(overlay=...)``). It comes from two places, combined by :func:`build_overlay`:

- ``--params FILE``: a TOML file laid out like ``params.toml`` -- ``[section]`` tables holding
  only the keys to change; ``schema_version`` may be left out, and must match if given::

      # faster run-up, shorter dwell
      [entry]
      speed = 1.2

      [planner]
      dwell = 0.5

- ``--set section.key=value`` (repeatable): the value is read as a TOML value (``0.5``, ``3``,
  ``true``, ``"text"``, ``[1, 2]``); a bare word that is not TOML (``fast``) is taken as text.
  ``--set planner.dwell=0.5 --set tyre.friction=0.3``.

The file comes first, then each ``--set`` in order; a later value wins. A section or key that
``params.toml`` does not have is an error listing the valid names, and every value is checked
exactly like the file's. The loaded :class:`~mjdrift.params.Params` records what was changed
(``params.overrides``, JSON-ready as ``params.overrides_dict``), for the run's summary.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mjdrift.params import (
    SCHEMA_VERSION,
    ParameterError,
    check_overlay,
    merge_overlays,
    read_toml,
)

__all__ = ["build_overlay", "merge_overlays", "parse_assignment", "read_overlay"]

_KEY = re.compile(r"[A-Za-z0-9_-]+")
_FORM = "expected section.key=value, e.g. planner.dwell=0.5"


def parse_assignment(text: str) -> tuple[tuple[str, str], Any]:
    """``"planner.dwell=0.5"`` -> ``(("planner", "dwell"), 0.5)``.

    The value is parsed as a TOML value; text that is not valid TOML is kept as a string.
    Raises :class:`ParameterError` for a missing ``=``, an empty value or a key that is not
    ``section.key`` (the names themselves are checked by :func:`build_overlay`)."""
    if not isinstance(text, str) or "=" not in text:
        raise ParameterError(f"override {text!r}: no '='; {_FORM}")
    key, _, raw = text.partition("=")
    parts = key.strip().split(".")
    if len(parts) != 2 or not all(_KEY.fullmatch(part) for part in parts):
        raise ParameterError(f"override {text!r}: {key.strip()!r} is not section.key; {_FORM}")
    raw = raw.strip()
    if not raw:
        raise ParameterError(f"override {text!r}: no value after '='; {_FORM} "
                             '(write "" for empty text)')
    return (parts[0], parts[1]), _toml_value(raw)


def _toml_value(raw: str) -> Any:
    """``raw`` read as one TOML value, or ``raw`` itself if it is not one."""
    try:
        doc = tomllib.loads(f"value = {raw}\n")
    except tomllib.TOMLDecodeError:
        return raw
    return doc["value"] if list(doc) == ["value"] else raw


def read_overlay(path: str | Path) -> dict[str, dict[str, Any]]:
    """Read a TOML overlay file (``[section]`` tables of the keys to change, ``schema_version``
    optional) into ``{section: {key: value}}``.  Raises :class:`ParameterError` naming the file
    if it is missing, unreadable, not UTF-8 TOML, of another schema version, or names a section
    or key ``params.toml`` does not have."""
    path = Path(path)
    data = read_toml(path)
    if "schema_version" in data:
        version = data.pop("schema_version")
        if version != SCHEMA_VERSION:
            raise ParameterError(f"{path}: schema_version is {version!r}, this mjdrift reads "
                                 f"{SCHEMA_VERSION} (or leave it out of an overlay)")
    check_overlay(data, str(path))
    return {name: dict(table) for name, table in data.items()}


def build_overlay(params_file: str | Path | None,
                  assignments: Iterable[str] = ()) -> dict[str, dict[str, Any]]:
    """The overlay of ``--params FILE`` (``None``: none) and the ``--set`` assignments, in
    that order, a later value winning; every name checked (values are checked on load)."""
    overlay = read_overlay(params_file) if params_file is not None else {}
    for text in assignments:
        (section, key), value = parse_assignment(text)
        single = {section: {key: value}}
        check_overlay(single, f"override {text!r}")
        overlay = merge_overlays(overlay, single)
    return overlay
