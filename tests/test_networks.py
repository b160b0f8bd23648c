import torch

from esc_cli.networks import torch_threads

DENORMAL = 1e-39  # below float32's smallest normal number, 1.18e-38


def test_torch_threads_sets_threads_and_flushes_denormals_then_restores():
    before = torch.get_num_threads()
    tiny = torch.tensor([DENORMAL], dtype=torch.float32)
    with torch_threads(1):
        assert torch.get_num_threads() == 1
        assert (tiny * 1.0).item() == 0.0  # flushed to zero
    assert torch.get_num_threads() == before
    assert (tiny * 1.0).item() > 0.0  # back to IEEE gradual underflow
