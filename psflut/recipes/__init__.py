"""Built-in recipes, installed with the package and accepted by name wherever a recipe
file is (``psflut build-tables default``, ``Recipe.from_toml("tirf-na149-oil")``).

``psflut recipe --list`` lists them; ``psflut recipe NAME -o FILE.toml`` writes one to
edit. ``default`` is the paper's system, ``paper-na07-astig75``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

from .._toml import read_toml
from ..errors import ConfigError

__all__ = ["ALIASES", "DEFAULT", "names", "canonical", "builtin", "text", "describe",
           "read_recipe"]

#: The default recipe's name (``default`` is its alias).
DEFAULT = "paper-na07-astig75"
#: Other names of built-in recipes.
ALIASES = {"default": DEFAULT}


def names() -> list[str]:
    """The built-in recipes' names (file stems), sorted."""
    return sorted(p.name[:-5] for p in resources.files(__name__).iterdir()
                  if p.name.endswith(".toml"))


def canonical(name: str) -> str | None:
    """The built-in recipe ``name`` (or an alias) stands for, or None."""
    if not isinstance(name, str):
        return None
    name = ALIASES.get(name, name)
    return name if name in names() else None


def builtin(spec) -> str | None:
    """The built-in recipe ``spec`` names, or None: a path or a file of that name in the
    current folder (which wins over a built-in) is not one."""
    return canonical(spec) if isinstance(spec, str) and not Path(spec).exists() else None


def text(name: str) -> str:
    """The TOML text of a built-in recipe (by name or alias)."""
    found = canonical(name)
    if found is None:
        raise ConfigError(f"no built-in recipe {name!r}; built-in: {_listing()}")
    return resources.files(__name__).joinpath(found + ".toml").read_text(encoding="utf-8")


def describe(name: str) -> str:
    """A built-in recipe's one-line summary (its first comment line)."""
    first = text(name).splitlines()[0]
    return first.lstrip("#").strip() if first.startswith("#") else ""


def read_recipe(spec) -> tuple[dict[str, Any], str]:
    """Parse a recipe given as a TOML path or a built-in name.

    An existing file wins over a built-in of the same name. Returns the parsed data and
    a label for messages (the path, or ``built-in recipe NAME``).
    """
    found = builtin(spec)
    if found is not None:
        label = f"built-in recipe {found}"
        return read_toml(label, text=text(found)), label
    path = Path(spec)
    if not path.exists() and path.suffix == "" and len(path.parts) == 1:
        raise ConfigError(f"{spec}: no such recipe file, nor a built-in recipe (built-in: "
                          f"{_listing()}; psflut recipe --list)")
    return read_toml(path), str(path)


def _listing() -> str:
    return ", ".join([*ALIASES, *names()])
