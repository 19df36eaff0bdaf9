import pytest
import torch


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # The nets in these tests are tiny: intra-op threads buy nothing and, on a shared CPU,
    # spinning threads make the training tests' wall time erratic.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
