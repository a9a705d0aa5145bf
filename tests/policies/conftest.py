import pytest

from uavbridge.config import DEFAULT
from uavbridge.scenario import builtin, generate


@pytest.fixture
def cfg():
    return DEFAULT


@pytest.fixture
def few_scenarios():
    return generate("train", 4, 11) + [builtin("symmetric-trap")]


@pytest.fixture(autouse=True)
def one_torch_thread():
    """The machine is shared: multi-threaded torch on small nets only contends."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
