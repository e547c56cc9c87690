"""
Tier A, issue 15: evaluate.py's progress counts the work inside runs, plainly off a terminal.

The runs report the fraction of their insertion done through a file; the progress line adds
those fractions to the finished runs; a non-terminal stream gets whole lines, never a carriage
return; the hook only reads the run (the results are those of a run without it).
"""

import io
from pathlib import Path

import pytest

from needle_evaluation import evaluate, harness

pytestmark = pytest.mark.core

CFG = {'plant': 'model', 'sensing': 'tip', 'max_depth_m': 0.03, 'period_s': 1.0}
WALL_CLOCK = ('wall_s', 'solve_mean_ms', 'solve_max_ms')  # measured, not computed


def test_the_line_counts_the_fractions_of_the_running_runs(tmp_path: Path) -> None:
    out = io.StringIO()
    bar = evaluate.Progress(4, out, tty=False, files=tmp_path)
    (tmp_path / '0.progress').write_text('50')
    (tmp_path / '1.progress').write_text('30')
    assert bar.work() == pytest.approx(0.8)
    assert '0/4 runs,  20.0 % of the work' in bar.line()
    bar.finished(0, 'straight nmpc seed 0')  # its file no longer counts as running
    assert bar.work() == pytest.approx(1.3)
    assert '1/4 runs,  32.5 % of the work' in bar.line()
    text = out.getvalue()
    assert '\r' not in text and text.endswith('\n') and len(text.splitlines()) == 1
    tty = io.StringIO()
    evaluate.Progress(4, tty, tty=True, files=tmp_path).show()
    assert tty.getvalue().startswith('\r[') and '\n' not in tty.getvalue()


def test_a_run_reports_its_progress_and_the_same_result(tmp_path: Path) -> None:
    f = tmp_path / '0.progress'
    with_progress = evaluate.run_job(('straight', 'nmpc', 3, CFG, str(f)))
    assert int(f.read_text()) >= 90  # written up to the end of the insertion
    assert harness._progress_hook is None  # reset after the run
    without = evaluate.run_job(('straight', 'nmpc', 3, CFG))
    def strip(r: dict) -> dict:
        return {k: v for k, v in r.items() if k not in WALL_CLOCK}
    assert strip(with_progress) == strip(without)


def test_an_evaluation_to_a_non_terminal_writes_plain_lines(
        capsys: pytest.CaptureFixture[str]) -> None:
    doc = evaluate.evaluate(['straight'], ['nmpc'], 2, 3, CFG, progress=True)
    assert len(doc['runs']) == 2
    err = capsys.readouterr().err
    assert '\r' not in err
    lines = err.splitlines()
    assert lines[0].startswith('[') and '0/2 runs' in lines[0]
    assert '1/2 runs' in lines[-2] and 'straight nmpc seed 3' in lines[-2]
    assert '2/2 runs, 100.0 % of the work' in lines[-1]
