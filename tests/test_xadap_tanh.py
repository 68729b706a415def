"""`TanhMLP` (tanh as 2 sigmoid(2x) − 1) against the same layers with `nn.Tanh`: values and gradients."""
import torch
from torch import nn

from policies.xadap.network import TanhMLP


def _pair():
    torch.manual_seed(0)
    layers = [nn.Linear(15, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 4)]
    reference = nn.Sequential(*layers)
    return TanhMLP(*layers), reference


def test_values_match_torch_tanh_at_deployment_and_in_training():
    mlp, reference = _pair()
    x = torch.randn(512, 15) * 3.0  # well into tanh's saturation
    x0 = x.clone()
    with torch.no_grad():
        want = reference(x)
        got_inplace = mlp(x)  # the in-place path
    got_grad = mlp(x.requires_grad_())  # the out-of-place path
    assert torch.allclose(got_inplace, want, atol=2e-6, rtol=0)
    assert torch.allclose(got_grad, want, atol=2e-6, rtol=0)
    assert torch.equal(x.detach(), x0)  # in place only on the layers' own outputs, never on the input


def test_gradients_match_torch_tanh():
    mlp, reference = _pair()
    x = torch.randn(64, 15, requires_grad=True)
    g_ref = torch.autograd.grad(reference(x).square().sum(), [x, *reference.parameters()])
    g_mlp = torch.autograd.grad(mlp(x).square().sum(), [x, *mlp.parameters()])
    for a, b in zip(g_mlp, g_ref):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4)
