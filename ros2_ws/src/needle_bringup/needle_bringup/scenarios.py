"""
The scenario files (``share/needle_bringup/config/scenarios``), found by the ament index.

On a colcon install they are installed by ``setup.py``'s ``data_files``; in this repository's
development install ``scripts/setup_env.sh`` links the source directory into the venv's
``share/`` the way ``colcon build --symlink-install`` does, so both are found the same way.
"""

from pathlib import Path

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
