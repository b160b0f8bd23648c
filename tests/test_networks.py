import torch

from esc_cli.base.device import torch_threads

DENORMAL = 1e-39  # below float32's smallest normal number, 1.18e-38


def test_torch_threads_sets_threads_and_flushes_denormals_then_restores():
    before = torch.get_num_threads()
    tiny = torch.tensor([DENORMAL], dtype=torch.float32)
    with torch_threads(1):
        assert torch.get_num_threads() == 1
        assert (tiny * 1.0).item() == 0.0  # flushed to zero
    assert torch.get_num_threads() == before
    assert (tiny * 1.0).item() > 0.0  # back to IEEE gradual underflow


def text_case(n=3, t=11, b=5, seed=0):
    from esc_cli.rl.qnets import BatchedMLP, TextInput

    gen = torch.Generator().manual_seed(seed)
    table = torch.randn(t, 384, generator=gen)
    inputs = TextInput(torch.randn(n, b, 147, generator=gen),
                       torch.randint(0, t, (n, b), generator=gen), table)
    return BatchedMLP(n, [147 + 384, 32, 32, 6], list(range(n))), inputs


def test_text_projected_once_equals_the_joined_input_forward_and_backward():
    """Q's first layer on TextInput (each text projected once) is the layer on the joined
    (N, B, 531) input, up to float rounding; so are all the gradients."""
    with torch_threads(1):
        net, inputs = text_case()
        projected = net(inputs)
        projected.square().sum().backward()
        grads = {k: p.grad.clone() for k, p in net.named_parameters()}
        net.zero_grad()
        joined = net(inputs.joined())
        joined.square().sum().backward()
        assert torch.allclose(projected, joined, atol=1e-5)
        for name, p in net.named_parameters():
            assert torch.allclose(grads[name], p.grad, atol=1e-5, rtol=1e-4), name
        with torch.no_grad():  # the cached projection (outside autograd) is the same
            assert torch.equal(net(inputs), projected.detach())
            assert torch.equal(net(inputs), projected.detach())


def test_a_cached_text_projection_follows_the_weights_and_the_table():
    with torch_threads(1):
        net, inputs = text_case()
        with torch.no_grad():
            before = net(inputs)
            net.layers[0].weight.add_(0.1)  # an in-place change bumps the version
            assert not torch.equal(net(inputs), before)
            grown = inputs._replace(table=torch.cat([inputs.table, torch.ones(1, 384)]))
            after = net(inputs)
            assert torch.equal(net(grown), after)  # the old rows keep their projection
            wider = inputs._replace(text_ids=torch.full_like(inputs.text_ids, 11),
                                    table=grown.table)
            assert torch.allclose(net(wider), net(wider.joined()), atol=1e-5)
