"""The one process pool: job order, and an interrupt that never hangs on killed workers."""

import subprocess
import sys
from pathlib import Path

from pipeline.infra.parallel import FanOut, WorkerPool, imap_jobs, split_longest_first

ROOT = Path(__file__).parents[1]


def _square(state, job):
    return (state or 0) + job * job


def test_results_come_in_job_order_with_one_worker_or_two():
    jobs = list(range(12))
    assert list(imap_jobs(FanOut(_square, jobs, 1, "t", "job"))) == [j * j for j in jobs]
    assert list(imap_jobs(FanOut(_square, jobs, 2, "t", "job"))) == [j * j for j in jobs]


def test_an_interrupt_after_workers_were_killed_still_ends_the_pool():
    """Pool.terminate() waits forever on the queue lock an idle worker held when it was
    killed (as a SIGTERM to a stage's process group kills them); WorkerPool must not."""
    script = (
        "import os, signal, time\n"
        "from pipeline.infra.parallel import WorkerPool\n"
        "from tests.test_parallel import _square\n"
        "try:\n"
        "    with WorkerPool(2) as pool:\n"
        "        assert list(pool.imap(_square, [1, 2, 3])) == [1, 4, 9]\n"
        "        time.sleep(0.5)  # idle: one worker waits on the queue, holding its lock\n"
        "        for worker in pool._pool._pool:\n"
        "            os.kill(worker.pid, signal.SIGKILL)\n"
        "        time.sleep(0.5)\n"
        "        raise KeyboardInterrupt\n"
        "except KeyboardInterrupt:\n"
        "    print('ended')\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0 and done.stdout.strip() == "ended", done.stderr[-2000:]


def test_a_pool_closes_gracefully_when_all_is_done():
    with WorkerPool(2, None) as pool:
        assert list(pool.imap(_square, [4, 5])) == [16, 25]
    assert all(not w.is_alive() for w in pool._pool._pool)


def test_killed_workers_broken_connections_print_no_traceback(monkeypatch):
    """Ctrl-C kills workers that may still be receiving (a torch tensor's file descriptor over
    multiprocessing's resource-sharer socket); the helper thread's broken connection is not
    reported, anything else still is."""
    import threading

    seen = []
    monkeypatch.setattr(sys, "excepthook", lambda kind, value, tb: seen.append(kind))
    monkeypatch.setattr(threading, "excepthook", lambda args: seen.append(args.exc_type))
    pool = WorkerPool(2)
    pool.close(graceful=False)
    for kind in (ConnectionResetError, BrokenPipeError, EOFError, ValueError):
        sys.excepthook(kind, kind(), None)
        threading.excepthook(threading.ExceptHookArgs([kind, kind(), None, None]))
    assert seen == [ValueError, ValueError]


def test_a_long_group_is_split_only_where_that_evens_the_workers():
    heads = lambda n, costs: [(k, range(n), c) for k, c in costs]  # noqa: E731
    costs = (("cbm", 1.0), ("capsule", 1.8), ("attention", 1.4))
    # Whole heads on two workers: capsule (9) against cbm + attention (12). Capsule halved
    # (5.4 + 3.6): 10.6 against 10.4; attention halved as well would give 11.8, so it stays.
    assert split_longest_first(heads(5, costs), 2) == [
        ("attention", (0, 1, 2, 3, 4)),
        ("capsule", (0, 1, 2)),
        ("cbm", (0, 1, 2, 3, 4)),
        ("capsule", (3, 4)),
    ]
    # One worker gains nothing from a split; one member each cannot be split; longest first.
    assert split_longest_first(heads(3, costs), 1) == [
        ("capsule", (0, 1, 2)),
        ("attention", (0, 1, 2)),
        ("cbm", (0, 1, 2)),
    ]
    assert split_longest_first(heads(1, costs), 2) == [
        ("capsule", (0,)),
        ("attention", (0,)),
        ("cbm", (0,)),
    ]
    # One group of four on two workers: two halves, and no further.
    assert split_longest_first([("a", "wxyz", 1.0)], 2) == [("a", ("w", "x")), ("a", ("y", "z"))]


def test_the_paper_profiles_cohorts_and_runs_parquets_order_whatever_order_they_ran_in():
    """The ccwnet stage's jobs at the paper profile: capsule's seeds split 0-2 / 3-4, every run
    in exactly one cohort; rows handed back cohort by cohort come out head, regime, seed."""
    import itertools

    from pipeline.profiles import get_profile
    from pipeline.stages import ccwnet

    cfg = get_profile("paper").ccwnet
    jobs = ccwnet._jobs(get_profile("paper"), Path("/staged"), {})
    layout = [(head, sorted({key.seed for key, _ in runs})) for _, _, head, runs, _ in jobs]
    assert layout == [
        ("attention", [0, 1, 2, 3, 4]),
        ("capsule", [0, 1, 2]),
        ("cbm", [0, 1, 2, 3, 4]),
        ("capsule", [3, 4]),
    ]
    assert [index for _, index, *_ in jobs] == [0, 1, 2, 3]
    keys = [key for *_, runs, _ in jobs for key, _ in runs]
    want = list(itertools.product(cfg.heads, cfg.regimes, cfg.seeds))
    assert sorted(tuple(k) for k in keys) == sorted(want)  # each run once
    rows = [{"head": k.head, "regime": k.regime, "seed": k.seed} for k in keys]
    assert [(r["head"], r["regime"], r["seed"]) for r in ccwnet._in_order(rows, cfg)] == want
