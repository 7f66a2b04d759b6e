import os
import subprocess
import sys

# Every Ray instance of the tests is local. Ray reads this when it is imported (torchrl imports it): at 0, a
# local instance listens on 127.0.0.1 only; otherwise Ray 2.61 replaces the node address 127.0.0.1 by the
# machine's own address and listens on every interface (tests/test_async_learners.py checks the sockets).
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


HOLD = ("import sys, time\nfrom crail_torchrl.learner.run_lock import hold_run_folder\n"
        "with hold_run_folder(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(600)\n")


@pytest.fixture
def hold_elsewhere():
    """``hold_elsewhere(folder)`` starts another process that holds the run folder (``hold_run_folder``) and
    returns it once it does; kill it to end the hold. Every one still running is killed after the test."""
    started = []

    def start(folder):
        holder = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True)
        started.append(holder)
        assert holder.stdout.readline().strip() == "held"
        return holder

    yield start
    for holder in started:
        holder.kill()
        holder.wait()
