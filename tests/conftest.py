import os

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
