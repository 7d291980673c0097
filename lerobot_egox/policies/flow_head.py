"""The flow-matching action expert (``--policy.action_head=flow``): a conditional flow over one slot's chunk.

Rectified flow (Lipman et al., 2023; Liu et al., 2023), as the action experts of pi0 and GR00T use it: a path
``x_tau = (1 - tau) * noise + tau * action`` from Gaussian noise (``tau = 0``) to the normalised action chunk
(``tau = 1``), and an MLP that reads the flattened trunk output, ``x_tau`` and ``tau`` and predicts the velocity
``action - noise``. Training regresses that velocity (squared error per element, masked and averaged by the
policy like the L1 head's error); inference integrates the learned velocity field from noise with
``n_steps`` Euler steps. Unlike an L1 head, which predicts one chunk per observation (the median where the
demonstrations disagree), the samples follow every mode of the demonstrated chunks.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

# Sine-cosine features of the flow time tau in [0, 1] that the velocity MLP reads.
TIME_FEATURES = 32
# Period of the slowest time feature, in units of tau; the fastest has period 1 / (TIME_FEATURES / 2).
TIME_MAX_PERIOD = 2.0


def time_features(tau: Tensor, size: int = TIME_FEATURES) -> Tensor:
    """(n,) flow times -> (n, size) sine-cosine features at geometrically spaced frequencies."""
    half = size // 2
    freqs = 2 * math.pi / TIME_MAX_PERIOD * torch.exp(torch.linspace(0.0, math.log(half), half, device=tau.device))
    angles = tau.unsqueeze(-1).to(freqs.dtype) * freqs
    return torch.cat([torch.sin(angles), torch.cos(angles)], -1).to(tau.dtype)


class FlowMatchingExpert(nn.Module):
    """Velocity field of one action slot's chunk, conditioned on the trunk output.

    ``forward(condition)`` samples a chunk (so it stands where an L1 expert's MLP does); :meth:`velocity_error`
    is the training error. Shapes: condition (n, condition_dim); chunks flattened (n, chunk_size * slot_size).
    """

    def __init__(self, condition_dim: int, chunk_size: int, slot_size: int, hidden_dim: int, n_steps: int) -> None:
        super().__init__()
        self.action_dim = chunk_size * slot_size
        self.n_steps = n_steps
        self.net = nn.Sequential(
            nn.Linear(condition_dim + self.action_dim + TIME_FEATURES, hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, self.action_dim),
        )

    def velocity(self, condition: Tensor, x: Tensor, tau: Tensor) -> Tensor:
        """Predicted velocity (n, action_dim) at points ``x`` (n, action_dim) and flow times ``tau`` (n,)."""
        return self.net(torch.cat([condition, x, time_features(tau)], -1))

    def velocity_error(self, condition: Tensor, action: Tensor) -> Tensor:
        """Squared error (n, action_dim) of the predicted velocity at a random time on the path from fresh noise to
        ``action`` (normalised, flattened; entries the policy masks may hold anything finite)."""
        noise = torch.randn_like(action)
        tau = torch.rand(action.shape[0], device=action.device, dtype=action.dtype)
        x = (1.0 - tau.unsqueeze(-1)) * noise + tau.unsqueeze(-1) * action
        return (self.velocity(condition, x, tau) - (action - noise)).square()

    def forward(self, condition: Tensor) -> Tensor:
        """A sampled chunk (n, action_dim): Euler integration of the velocity from noise over ``n_steps``."""
        x = torch.randn(condition.shape[0], self.action_dim, device=condition.device, dtype=condition.dtype)
        dt = 1.0 / self.n_steps
        for step in range(self.n_steps):
            tau = torch.full((condition.shape[0],), step * dt, device=condition.device, dtype=condition.dtype)
            x = x + dt * self.velocity(condition, x, tau)
        return x
