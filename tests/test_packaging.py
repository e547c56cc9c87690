"""
Tier A: the packages as installed, and what the tree must not do.

Read with ``ast`` (no regular expressions over source): no ``sys.path`` edits in ros2_ws, scripts
or tests; every first-party import inside ``ros2_ws/src/<pkg>`` is declared in that package's
package.xml; needle_mpc imports neither needle_robot nor needle_sim; no rerun or flaky markers;
every test module has one tier marker; every ``console_scripts`` entry of every setup.py
resolves to an importable function of the installed package.
"""

import ast
import configparser
import importlib
import importlib.metadata
from pathlib import Path
import site
import sys
from typing import Iterator
import xml.etree.ElementTree as ET

import pytest

pytestmark = pytest.mark.core

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / 'ros2_ws' / 'src'
PACKAGES = sorted(p.name for p in SRC.iterdir() if (p / 'package.xml').exists())
TIERS = ('core', 'node', 'graph')
SKIP_DIRS = {'.venv', 'build', 'install', 'log', 'runs', '__pycache__'}
SYS_PATH_MUTATORS = {'insert', 'append', 'extend', 'remove', 'pop', 'clear', '__setitem__',
                     '__iadd__'}


def _py_files(*roots: Path) -> Iterator[Path]:
    for root in roots:
        for path in sorted(root.rglob('*.py')):
            if not SKIP_DIRS.intersection(path.relative_to(ROOT).parts):
                yield path


_TREES: dict[Path, ast.Module] = {}  # each file parsed once for the module's tests (read only)


@pytest.fixture(autouse=True, scope='module')
def _trees_dropped_after() -> Iterator[None]:
    yield
    _TREES.clear()


def _parse(path: Path) -> ast.Module:
    if path not in _TREES:
        _TREES[path] = ast.parse(path.read_text(), filename=str(path))
    return _TREES[path]


def _is_sys_path(node: ast.AST) -> bool:
    return (isinstance(node, ast.Attribute) and node.attr == 'path'
            and isinstance(node.value, ast.Name) and node.value.id == 'sys')


def sys_path_edits(tree: ast.Module) -> list[int]:
    """Line numbers that change ``sys.path`` (or add a site directory)."""
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            f = node.func
            if _is_sys_path(f.value) and f.attr in SYS_PATH_MUTATORS:
                lines.append(node.lineno)
            elif (f.attr == 'addsitedir' and isinstance(f.value, ast.Name)
                  and f.value.id == 'site'):
                lines.append(node.lineno)
        elif isinstance(node, (ast.Assign, ast.AugAssign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for t in targets:
                if _is_sys_path(t) or (isinstance(t, ast.Subscript) and _is_sys_path(t.value)):
                    lines.append(node.lineno)
        elif isinstance(node, ast.ImportFrom) and node.module == 'sys':
            if any(a.name == 'path' for a in node.names):
                lines.append(node.lineno)
    return sorted(lines)


def imported_modules(tree: ast.Module) -> set[str]:
    """Absolute module names imported anywhere in the module (lazy imports included)."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
    return out


def declared_depends(package_xml: Path) -> set[str]:
    """``<exec_depend>`` and ``<depend>`` (which implies exec_depend) of a package.xml."""
    root = ET.parse(package_xml).getroot()
    return {e.text.strip() for tag in ('exec_depend', 'depend') for e in root.iter(tag)
            if e.text}


def console_scripts(setup_py: Path) -> dict[str, str]:
    """``name -> 'module:function'`` from the literal ``entry_points`` of a setup.py."""
    for node in ast.walk(_parse(setup_py)):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == 'setup':
            for kw in node.keywords:
                if kw.arg == 'entry_points':
                    entries = ast.literal_eval(kw.value).get('console_scripts', [])
                    pairs = (e.split('=', 1) for e in entries)
                    return {name.strip(): target.strip() for name, target in pairs}
            return {}
    raise AssertionError(f'{setup_py}: no setup() call')


def test_the_checks_see_what_they_look_for() -> None:
    edits = ast.parse('import sys\nsys.path.insert(0, "x")\nsys.path += ["y"]\n'
                      'sys.path[0:0] = ["z"]\nimport site\nsite.addsitedir("w")\n'
                      'print(sys.path)\n')
    assert sys_path_edits(edits) == [2, 3, 4, 6]  # reading sys.path (line 7) is no edit
    imports = ast.parse('import a.b\nfrom c.d import e\nfrom . import f\n'
                        'def g():\n    import h\n')
    assert imported_modules(imports) == {'a.b', 'c.d', 'h'}


def test_no_sys_path_edits() -> None:
    found = {}
    for path in _py_files(SRC, ROOT / 'scripts', ROOT / 'tests'):
        lines = sys_path_edits(_parse(path))
        if lines:
            found[str(path.relative_to(ROOT))] = lines
    for path in sorted((ROOT / 'scripts').glob('*.sh')):
        if 'sys.path' in path.read_text():
            found[str(path.relative_to(ROOT))] = ['sys.path']
    assert not found, found


def test_tests_import_the_installed_packages() -> None:
    # the packages are installed distributions, not directories a test put on sys.path
    for pkg in PACKAGES:
        assert importlib.metadata.distribution(pkg).metadata['Name'].replace('-', '_') == pkg
    # whatever of ros2_ws/src or scripts is on sys.path, the install's .pth files put there
    from_install: set[Path] = set()
    for sp in site.getsitepackages():
        for pth in Path(sp).glob('*.pth'):
            for line in pth.read_text().splitlines():
                if line and not line.startswith(('#', 'import')):
                    from_install.add((Path(sp) / line).resolve())
    ours = [Path(p).resolve() for p in sys.path if p]
    ours = [p for p in ours if p == SRC or SRC in p.parents or p == ROOT / 'scripts']
    assert set(ours) <= from_install, sorted(set(ours) - from_install)
    assert SRC not in ours and ROOT / 'scripts' not in ours


@pytest.mark.parametrize('pkg', PACKAGES)
def test_first_party_imports_are_declared(pkg: str) -> None:
    declared = declared_depends(SRC / pkg / 'package.xml')
    missing: dict[str, set[str]] = {}
    for path in _py_files(SRC / pkg):
        for module in imported_modules(_parse(path)):
            top = module.split('.')[0]
            if top in PACKAGES and top != pkg and top not in declared:
                missing.setdefault(top, set()).add(str(path.relative_to(SRC)))
    assert not missing, f'{pkg}/package.xml lacks <exec_depend> on: {missing}'


# Third-party import name -> its rosdep key (a ROS package imports under its own name).
ROSDEP_KEYS = {'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'cv2': 'python3-opencv',
               'yaml': 'python3-yaml', 'matplotlib': 'python3-matplotlib',
               'rosbags': 'python3-rosbags', 'mcap': 'python3-mcap',
               'zstandard': 'python3-zstandard', 'lz4': 'python3-lz4',
               'distributed': 'python3-distributed',
               # from PyPI (rosdep's -pip keys): OpenIGTLink, the Foxglove SDK
               'pyigtl': 'python3-pyigtl-pip', 'foxglove': 'python3-foxglove-sdk-pip'}
ROS_PACKAGES = {'rclpy', 'rcl_interfaces', 'builtin_interfaces', 'std_msgs', 'geometry_msgs',
                'sensor_msgs', 'visualization_msgs', 'diagnostic_msgs', 'rosgraph_msgs',
                'lifecycle_msgs', 'ament_index_python'}


@pytest.mark.parametrize('pkg', PACKAGES)
def test_third_party_imports_are_declared(pkg: str) -> None:
    # what rosdep installs: every module a package imports that is neither the standard
    # library nor one of ours is an <exec_depend> under its rosdep key (setup.py excluded)
    declared = declared_depends(SRC / pkg / 'package.xml')
    missing: dict[str, set[str]] = {}
    for path in _py_files(SRC / pkg):
        if path.name == 'setup.py':
            continue
        for module in imported_modules(_parse(path)):
            top = module.split('.')[0]
            if top in sys.stdlib_module_names or top in PACKAGES:
                continue
            assert top in ROSDEP_KEYS or top in ROS_PACKAGES, (
                f'{path.relative_to(SRC)} imports {top}: add its rosdep key to ROSDEP_KEYS')
            key = ROSDEP_KEYS.get(top, top)
            if key not in declared:
                missing.setdefault(key, set()).add(str(path.relative_to(SRC)))
    assert not missing, f'{pkg}/package.xml lacks <exec_depend> on: {missing}'


def _pytest_options(path: Path, section: str) -> dict[str, str]:
    cfg = configparser.ConfigParser(interpolation=None)
    cfg.read(path)
    return {k: ' '.join(v.split()) for k, v in cfg[section].items()}


REPO_TESTS = {'test_packaging.py', 'test_colcon_build.py'}  # the repository's, not a package's


def test_colcon_test_runs_every_test_module_once_with_the_suites_options() -> None:
    # colcon test runs pytest in each package directory: its setup.cfg [tool:pytest] names
    # the package's tests in tests/ and carries pytest.ini's options (markers, addopts, ...)
    suite = _pytest_options(ROOT / 'pytest.ini', 'pytest')
    owner: dict[Path, list[str]] = {}
    for pkg in PACKAGES:
        opts = _pytest_options(SRC / pkg / 'setup.cfg', 'tool:pytest')
        assert {k: v for k, v in opts.items() if k != 'testpaths'} == {
            k: v for k, v in suite.items() if k != 'testpaths'}, pkg
        setup = ast.unparse(_parse(SRC / pkg / 'setup.py'))
        assert "tests_require=['pytest']" in setup, f'{pkg}: colcon matches pytest by it'
        for pattern in opts['testpaths'].split():
            found = sorted((SRC / pkg).glob(pattern)) if '*' in pattern else [
                (SRC / pkg / pattern)]
            assert found and all(f.exists() for f in found), (pkg, pattern)
            for f in found:
                files = sorted(f.rglob('test_*.py')) if f.is_dir() else [f]
                for m in files:
                    owner.setdefault(m.resolve(), []).append(pkg)
    every = {m.resolve() for m in (ROOT / 'tests').rglob('test_*.py')
             if m.name not in REPO_TESTS}
    assert sorted(every - set(owner)) == [], 'test modules no package runs'
    assert {str(m): o for m, o in owner.items() if len(o) > 1} == {}, 'run twice'


def test_controller_does_not_import_the_simulator() -> None:
    found = [(str(path.relative_to(SRC)), module)
             for path in _py_files(SRC / 'needle_mpc')
             for module in imported_modules(_parse(path))
             if module.split('.')[0] in ('needle_robot', 'needle_sim')]
    assert not found, found
    declared = declared_depends(SRC / 'needle_mpc' / 'package.xml')
    assert 'needle_robot' not in declared and 'needle_sim' not in declared


def test_launcher_and_parameter_table_do_not_import_each_other() -> None:
    # param_table (the generator) imports the launcher's node table; the launcher reads the
    # generated data file, never the generator
    bringup = SRC / 'needle_bringup' / 'needle_bringup'
    assert 'needle_bringup.launcher' in imported_modules(_parse(bringup / 'param_table.py'))
    launcher = imported_modules(_parse(bringup / 'launcher.py'))
    assert not {m for m in launcher if m.startswith('needle_bringup.param_table')}


def _marks(node: ast.AST) -> Iterator[str]:
    """The dotted names of every ``pytest.mark.X`` reached from ``node``."""
    for sub in ast.walk(node):
        if (isinstance(sub, ast.Attribute) and isinstance(sub.value, ast.Attribute)
                and sub.value.attr == 'mark'):
            yield sub.attr


def test_no_rerun_or_flaky_markers() -> None:
    found = {}
    for path in _py_files(ROOT / 'tests'):
        tree = _parse(path)
        bad = sorted({m for m in _marks(tree) if 'flaky' in m or 'rerun' in m})
        calls = sorted({kw.arg for n in ast.walk(tree) if isinstance(n, ast.Call)
                        for kw in n.keywords if kw.arg in ('reruns', 'reruns_delay')})
        if bad or calls:
            found[str(path.relative_to(ROOT))] = bad + calls
    assert not found, found
    config = (ROOT / 'pytest.ini').read_text()
    assert '--reruns' not in config and '-p no:rerunfailures' in config


def test_every_test_module_has_one_tier_marker() -> None:
    found = {}
    for path in sorted((ROOT / 'tests').rglob('test_*.py')):
        tiers = []
        for node in _parse(path).body:
            if isinstance(node, ast.Assign) and any(
                    isinstance(t, ast.Name) and t.id == 'pytestmark' for t in node.targets):
                tiers += [m for m in _marks(node.value) if m in TIERS]
        if len(tiers) != 1:
            found[str(path.relative_to(ROOT))] = tiers
    assert not found, f'modules without exactly one of {TIERS}: {found}'


@pytest.mark.parametrize('pkg', PACKAGES)
def test_console_scripts_resolve_to_functions(pkg: str) -> None:
    scripts = console_scripts(SRC / pkg / 'setup.py')
    installed = {ep.name: ep.value for ep in importlib.metadata.distribution(pkg).entry_points
                 if ep.group == 'console_scripts'}
    assert installed == scripts, 'the install is stale: run scripts/setup_env.sh'
    for name, target in scripts.items():
        module_name, _, func = target.partition(':')
        module = importlib.import_module(module_name)
        assert module_name.split('.')[0] == pkg, (name, target)
        assert callable(getattr(module, func, None)), (name, target)
