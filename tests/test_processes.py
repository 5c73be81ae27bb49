"""qsgf.processes: the worker pools of train-rl and the experiment runner return results in
order and turn a process that stops into one line saying why it may have stopped."""

import os

import pytest

from qsgf.processes import process_pool, results


def test_results_come_in_the_order_of_their_jobs():
    with process_pool(2) as pool:
        assert results([pool.submit(pow, 2, k) for k in range(6)]) == [1, 2, 4, 8, 16, 32]


def test_a_pool_whose_worker_stops_says_so_in_one_line():
    with process_pool(1) as pool:
        with pytest.raises(RuntimeError, match='a worker process stopped .*if __name__ == "__main__"') as err:
            results([pool.submit(os._exit, 3), pool.submit(pow, 2, 3)])
    assert "\n" not in str(err.value)


def test_a_job_error_is_raised_as_itself():
    with process_pool(1) as pool:
        with pytest.raises(ZeroDivisionError):
            results([pool.submit(divmod, 1, 0)])
