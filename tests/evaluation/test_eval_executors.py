"""
Tier A: evaluation jobs through the executors; a Dask cluster gives the local results.

The cluster is a ``distributed.LocalCluster`` in this process (``processes=False``: the
scheduler and its one worker thread talk over the in-process transport, no socket), shut down
in teardown.
"""

import json

from distributed import Client, LocalCluster
import pytest

from needle_evaluation import evaluate
from needle_evaluation.executors import DaskExecutor, LocalExecutor, make_executor

pytestmark = pytest.mark.core

# short insertions (30 mm) on the perturbed-model plant with tip sensing, nmpc every 1 s
CFG = {'plant': 'model', 'sensing': 'tip', 'max_depth_m': 0.03, 'period_s': 1.0}
WALL_CLOCK = ('wall_s', 'solve_mean_ms', 'solve_max_ms')  # measured, not computed


@pytest.fixture
def dask_cluster():
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                           dashboard_address=None)
    try:
        yield cluster
    finally:
        cluster.close()


@pytest.fixture
def dask_client(dask_cluster):
    client = Client(dask_cluster)
    try:
        yield client
    finally:
        client.close()


def _deterministic(doc: dict) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in WALL_CLOCK} for r in doc['runs']]


def test_dask_sweep_equals_the_local_sweep(dask_client):
    args = (['straight', 'obstacle'], ['nmpc'], 2, 3, CFG)
    local = evaluate.evaluate(*args, progress=False, executor=LocalExecutor(1))
    dask = evaluate.evaluate(*args, progress=False, executor=DaskExecutor(client=dask_client))
    assert len(local['runs']) == 4
    assert [(r['scenario'], r['seed']) for r in local['runs']] == [
        ('straight', 3), ('straight', 4), ('obstacle', 3), ('obstacle', 4)]
    assert _deterministic(dask) == _deterministic(local)
    assert sum(r['plans'] for r in local['runs']) > 0
    for a, b in zip(dask['summary'], local['summary']):
        assert {k: v for k, v in a.items() if k != 'wall_s_mean'} == {
            k: v for k, v in b.items() if k != 'wall_s_mean'}
    assert dask['config']['executor'] == 'Dask cluster at a given client'


def test_cli_scheduler_address_runs_the_jobs_there(dask_cluster, tmp_path, capsys):
    out = tmp_path / 'eval.json'
    argv = ['--scenario', 'I', '--controller', 'nmpc', '--runs', '1', '--seed', '2',
            '--plant', 'model', '--sensing', 'tip', '--depth', '0.02', '--period', '1.0',
            '--no-progress', '--json', str(out)]
    assert evaluate.main(argv + ['--scheduler', dask_cluster.scheduler_address]) == 0
    assert f'Dask cluster at {dask_cluster.scheduler_address}' in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc['config']['executor'] == f'Dask cluster at {dask_cluster.scheduler_address}'
    assert evaluate.main(argv + ['--workers', '1', '--json', str(tmp_path / 'local.json')]) == 0
    local = json.loads((tmp_path / 'local.json').read_text())
    assert _deterministic(doc) == _deterministic(local)
    assert doc['runs'][0]['scenario'] == 'straight' and doc['runs'][0]['plant'] == 'model'


def test_local_executor_yields_every_job_once_in_order():
    assert list(LocalExecutor(1).map(abs, [-2, 3, -5])) == [(0, 2), (1, 3), (2, 5)]
    assert list(LocalExecutor(2).map(abs, [-2, 3, -5, 7])) == [(0, 2), (1, 3), (2, 5), (3, 7)]


def test_make_executor_and_bad_arguments():
    assert isinstance(make_executor(2), LocalExecutor)
    ex = make_executor(2, 'tcp://127.0.0.1:8786')
    assert isinstance(ex, DaskExecutor) and ex.address == 'tcp://127.0.0.1:8786'
    with pytest.raises(ValueError, match='workers'):
        LocalExecutor(0)
    with pytest.raises(ValueError, match='address or a client'):
        DaskExecutor()
