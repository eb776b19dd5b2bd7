"""Data-parallel training (``training.parallel``): two processes, averaged gradients, one set
of weights; a rank stops when its parent is killed."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch
from conftest import REPO

from training import parallel


def _step_in_two(rank: int, rendezvous: Path, out: Path) -> None:
    torch.set_num_threads(1)                     # as training runs them: one thread each
    parallel.start(rank, 2, rendezvous)
    torch.manual_seed(rank)                      # each process starts from other weights …
    model = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.BatchNorm1d(3))
    parallel.broadcast_parameters(model)         # … until rank 0's are broadcast
    x = torch.randn(5, 4, generator=torch.Generator().manual_seed(10 + rank))  # its own data
    model(x).pow(2).sum().backward()
    local = [p.grad.clone() for p in model.parameters()]
    parallel.average_gradients(model)
    torch.optim.SGD(model.parameters(), lr=0.01).step()
    said = parallel.rank_zero_says(rank + 0.5, 7.0)
    torch.save({"local": local, "averaged": [p.grad for p in model.parameters()],
                "weights": [p.detach() for p in model.parameters()], "said": said},
               out / f"rank{rank}.pt")
    parallel.stop()


def test_two_processes_average_gradients_and_keep_one_set_of_weights(tmp_path):
    torch.multiprocessing.spawn(_step_in_two, args=(tmp_path / "rendezvous", tmp_path), nprocs=2)
    first, second = (torch.load(tmp_path / f"rank{rank}.pt") for rank in (0, 1))
    for mine, theirs, averaged, averaged_there in zip(first["local"], second["local"],
                                                      first["averaged"], second["averaged"]):
        assert not torch.allclose(mine, theirs)  # other data, other local gradients
        torch.testing.assert_close(averaged, (mine + theirs) / 2)
        assert torch.equal(averaged, averaged_there)
    for weights, weights_there in zip(first["weights"], second["weights"]):
        assert torch.equal(weights, weights_there)
    assert first["said"] == second["said"] == [0.5, 7.0]  # rank 0's values everywhere


SPAWNING_PARENT = """
import sys, time, torch
from training import parallel

def child(rank):
    parallel.die_with_parent()
    time.sleep(120)

if __name__ == "__main__":
    context = torch.multiprocessing.spawn(child, nprocs=1, join=False)
    print(context.processes[0].pid, flush=True)
    time.sleep(120)
"""


def test_a_rank_stops_when_its_parent_is_killed(tmp_path):
    """A run's parent killed (SIGKILL: no clean-up of its own) takes its ranks with it."""
    script = tmp_path / "parent.py"
    script.write_text(SPAWNING_PARENT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                              cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    child = int(parent.stdout.readline())
    os.kill(child, 0)  # running
    parent.send_signal(signal.SIGKILL)
    parent.wait(timeout=30)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    os.kill(child, signal.SIGKILL)
    raise AssertionError("the rank outlived its killed parent")
