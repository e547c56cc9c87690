"""
The scenario files (``share/needle_bringup/config/scenarios``), found by the ament index.

On a colcon install they are installed by ``setup.py``'s ``data_files``; in this repository's
development install ``scripts/setup_env.sh`` links the source directory into the venv's
``share/`` the way ``colcon build --symlink-install`` does, so both are found the same way.
"""

from functools import lru_cache
from pathlib import Path

from needle_common.geometry import ScenarioGeometry

PACKAGE = 'needle_bringup'


def scenarios_dir() -> Path:
    """``share/needle_bringup/config/scenarios`` of the installed package."""
    from ament_index_python.packages import (
        get_package_share_directory,
        PackageNotFoundError,
    )

    try:
        share = Path(get_package_share_directory(PACKAGE))
    except PackageNotFoundError as exc:
        raise ValueError(f'package {PACKAGE} is not in the ament index (AMENT_PREFIX_PATH); '
                         'source install/setup.bash or scripts/setup_env.sh') from exc
    return share / 'config' / 'scenarios'


def known_scenarios() -> list[str]:
    """Names of the installed scenario files (without .yaml)."""
    return sorted(p.stem for p in scenarios_dir().glob('*.yaml'))


def scenario_path(name_or_path: str) -> Path:
    """Resolve ``straight`` to the installed straight.yaml; a path is taken as is."""
    p = Path(name_or_path)
    if p.suffix in ('.yaml', '.yml') or p.exists():
        return p
    return scenarios_dir() / f'{name_or_path}.yaml'


@lru_cache(maxsize=32)
def scenario_geometry(name_or_path: str) -> ScenarioGeometry:
    """
    The scenario geometry of a scenario file (its ``/**`` keys, ``needle_common.geometry``).

    The in-process harness takes its scenarios' target, obstacle and desired path from here,
    so a launched graph and the harness run the same geometry.  ValueError naming the file.
    """
    import yaml

    path = scenario_path(name_or_path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
        common = (data.get('/**') or {}).get('ros__parameters') or {}
        return ScenarioGeometry.from_params(common, where=f'{path.name}: /**')
    except (OSError, AttributeError, yaml.YAMLError, ValueError) as exc:
        raise ValueError(f'{path}: no scenario geometry ({exc})') from None
