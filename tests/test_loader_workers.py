"""DataLoader workers start clean: a lock that another thread of the trainer holds at the
moment the workers start must not freeze them (a forked worker inherits it held, for ever)."""
from __future__ import annotations

import pickle
import threading
import time

import pytest

torch = pytest.importorskip("torch")

from superfusion.export.data import WORKER_CONTEXT, _WorkerInit  # noqa: E402

_LOCK = threading.Lock()


class _NeedsTheLock(torch.utils.data.Dataset):
    """Each item takes the module's lock, as library code takes its own (a pool's, a log's)."""

    def __len__(self) -> int:
        return 4

    def __getitem__(self, i: int) -> int:
        with _LOCK:
            return i


def test_workers_do_not_inherit_a_lock_held_by_another_thread():
    held, release = threading.Event(), threading.Event()

    def holder():
        with _LOCK:
            held.set()
            release.wait(30)

    t = threading.Thread(target=holder, daemon=True)
    t.start()
    held.wait(5)
    try:
        loader = torch.utils.data.DataLoader(_NeedsTheLock(), batch_size=2, num_workers=1,
                                             multiprocessing_context=WORKER_CONTEXT,
                                             worker_init_fn=_WorkerInit(0), timeout=60)
        it = iter(loader)  # the worker starts while the lock is held here
        time.sleep(0.5)
        release.set()
        assert [b.tolist() for b in it] == [[0, 1], [2, 3]]
    finally:
        release.set()
        t.join(5)


def test_the_worker_set_up_pickles_and_seeds_the_same():
    init = pickle.loads(pickle.dumps(_WorkerInit(41)))
    init(0)
    a = torch.rand(3)
    _WorkerInit(41)(0)
    assert torch.equal(a, torch.rand(3))
    assert WORKER_CONTEXT != "fork"
