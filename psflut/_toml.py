"""TOML helpers shared by the typed configurations (optics, recipes, cameras)."""

from __future__ import annotations

import tomllib
from numbers import Integral
from pathlib import Path
from typing import Any, Mapping

from .errors import ConfigError

__all__ = ["read_toml", "section", "toml_value", "reject_unknown"]


def read_toml(path: str | Path, text: str | None = None) -> dict[str, Any]:
    """Parse a TOML file (or ``text``, reported as coming from ``path``)."""
    path = Path(path)
    try:
        if text is not None:
            return tomllib.loads(text)
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a TOML file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def section(data: Mapping[str, Any], name: str, path, known) -> dict[str, Any]:
    """One section of a parsed file whose top-level sections must be among ``known``."""
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) {', '.join(unknown)}; "
                          f"known: {', '.join(known)}")
    value = data.get(name, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{path}: [{name}] must be a table")
    return value


def reject_unknown(data: Mapping[str, Any], known, source: str, what: str,
                   hint: str = "") -> None:
    """One-line error naming ``source`` when ``data`` has keys outside ``known``."""
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"{source}: unknown {what} key(s) {', '.join(unknown)}; known: "
                          f"{', '.join(known)}{hint}")


def toml_value(value: Any) -> str:
    """A number or boolean as TOML text that reads back to the same value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Integral):
        return str(int(value))
    text = repr(float(value))
    return text if ("." in text or "e" in text or "n" in text) else text + ".0"
