"""Where the shipped data lives: aircraft definitions, mission paths, built-in scenarios.

In a source checkout (and an editable install) the aircraft and mission paths sit at the top of
the repository; a wheel carries them inside the package as ``cosim/_data/``. Both work from any
working directory.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


def data_dir(name: str) -> Path:
    """Return the folder of shipped data called ``name`` ("aircraft" or "mission_paths").

    Raises
    ------
    FileNotFoundError
        If neither the installed copy nor the source-tree copy exists.
    """
    for candidate in (_PACKAGE / "_data" / name, _PACKAGE.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"shipped data folder {name!r} not found (looked in "
                            f"{_PACKAGE / '_data' / name} and {_PACKAGE.parent / name})")


def aircraft_dir() -> Path:
    """Folder that holds one sub-folder per JSBSim aircraft model."""
    return data_dir("aircraft")


def mission_paths_dir() -> Path:
    """Folder of the shipped mission path files (TOML)."""
    return data_dir("mission_paths")


def scenarios_dir() -> Path:
    """Folder of the built-in scenario files (TOML), part of the package itself."""
    return _PACKAGE / "scenarios"
