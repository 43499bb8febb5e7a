"""TOML helpers shared by the typed configurations (optics, recipes, cameras)."""

from __future__ import annotations

import stat
import tomllib
from numbers import Integral
from pathlib import Path
from typing import Any, Mapping

from .errors import ConfigError

__all__ = ["read_toml", "section", "toml_value", "reject_unknown"]


#: Largest configuration file read (bytes): recipes and camera files are a few kB.
MAX_TOML_BYTES = 1 << 20


def read_toml(path: str | Path, text: str | None = None) -> dict[str, Any]:
    """Parse a TOML file (or ``text``, reported as coming from ``path``).

    Only a regular file of at most :data:`MAX_TOML_BYTES` is read: a pipe or a device
    (a link to ``/dev/zero``) would block or never end."""
    path = Path(path)
    try:
        if text is not None:
            return tomllib.loads(text)
        mode = path.stat().st_mode
        if stat.S_ISDIR(mode):
            raise IsADirectoryError
        if not stat.S_ISREG(mode):
            raise ConfigError(f"{path}: not a regular file (a pipe, device or socket cannot "
                              "be a configuration file)")
        with path.open("rb") as fh:
            raw = fh.read(MAX_TOML_BYTES + 1)
        if len(raw) > MAX_TOML_BYTES:
            raise ConfigError(f"{path}: larger than {MAX_TOML_BYTES >> 20} MiB, not a "
                              "configuration file")
        return tomllib.loads(raw.decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a TOML file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read ({exc.strerror or exc})") from None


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
