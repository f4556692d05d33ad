"""The two pose-conditioned displacement networks of SOMA (paper section 4.1, supplementary "Network
Architecture") and the ablation architectures of Table 2.

Symbols: B frames in a batch, P = 9 (J - 1) pose features, N vertices per layer.

`SomaModel` holds the muscle network Psi_M and the skin-residual network Psi_S, both mapping pose features
r*(theta) (B, P) to canonical displacements (B, N, 3) in metres:
    D_musc = Psi_M(r*),  D_res = Psi_S(r*),  D_skin = D_musc + D_res.

Hidden block (every hidden layer of every architecture): Linear -> BatchNorm1d -> GELU -> Dropout(0.1).

`unet` (the paper's network), widths from the supplementary; e_k are encoder features, [a, b] concatenation:
    e1 = block(P -> 512)(r*)
    e2 = block(512 -> 1024)(e1)
    z  = block(1024 -> 1024)(e2)                     bottleneck
    u2 = block(1024 + 1024 -> 1024)([z, e2])         decoder layer mirroring the 1024 encoder layer
    u1 = block(1024 + 512 -> 512)([u2, e1])          decoder layer mirroring the 512 encoder layer
    D  = Linear(512 -> 3N)(u1)                       linear projection to the vertex displacements
`mlp`: the same widths without the concatenations (P -> 512 -> 1024 -> 1024 -> 1024 -> 512 -> 3N).
`linear`: one Linear(P -> 3N), the linear pose blend shapes of SMPL.

Output layer (all architectures):
- It is initialised to zero (weights and bias), so an untrained model predicts zero displacement: the
  posed result is exactly LBS of the bind layers, the paper's kinematic baseline, and the priors start at
  their rest value. Gradients still reach every layer after the first step, because the output layer's
  own gradient (features x loss gradient) is non-zero.
- It predicts centimetres, scaled to metres on the way out (OUTPUT_UNIT_M). Adam moves every weight by
  about the learning rate per step whatever the gradient's size, so the output unit sets the size of the
  steps in displacement space: with lr 1e-4 and 512 features a step moves an output by at most ~0.05
  units. Measured on the demo subject (324 training frames, so the paper's 20 epochs of 128 are 60 steps):
  millimetres let the 60 steps reach ~3 mm of displacement and the fit stalled at 10-20% below LBS on
  the training shots; centimetres (at most ~0.5 mm per step) fit the training shots to 30-50% below LBS in
  the same 60 steps; metres would make a single step move an output by up to 5 cm.
- In training mode it computes W h^T (3N, B) rather than h W^T (B, 3N): the result is stored
  vertex-major, so the energies' sparse operators see (N, 3B) matrices without a copy (see
  losses.vertex_major); the returned (B, N, 3) tensors are views of that storage. In eval mode (inference)
  it stores frame-major, which is what LBS and the (T, N, 3) stores read.
"""

from __future__ import annotations

import torch
from torch import nn

ARCHITECTURES = ("linear", "mlp", "unet")
HIDDEN_WIDTHS = (512, 1024, 1024)  # encoder 512, 1024; bottleneck 1024 (the decoder mirrors the encoder)
DROPOUT = 0.1
OUTPUT_UNIT_M = 1e-2  # the output layer predicts centimetres


def hidden_block(n_in: int, n_out: int, dropout: float = DROPOUT) -> nn.Sequential:
    """Linear -> BatchNorm1d -> GELU -> Dropout: (B, n_in) -> (B, n_out)."""
    return nn.Sequential(nn.Linear(n_in, n_out), nn.BatchNorm1d(n_out), nn.GELU(), nn.Dropout(dropout))


class DisplacementHead(nn.Module):
    """Linear (B, n_in) -> (B, N, 3), zero-initialised; parameters in nn.Linear's layout (weight (3N, n_in),
    bias (3N,)). In training mode the result is stored vertex-major ((N, 3, B) memory, for the loss); in
    eval mode frame-major ((B, N, 3) memory, for LBS and the stores). The values are the same."""

    def __init__(self, n_in: int, n_vertices: int):
        super().__init__()
        self.n_vertices = int(n_vertices)
        self.weight = nn.Parameter(torch.zeros(3 * self.n_vertices, n_in))
        self.bias = nn.Parameter(torch.zeros(3 * self.n_vertices))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        if not self.training:  # inference: frame-major storage, what LBS and the stores consume
            return torch.addmm(self.bias, h, self.weight.T).view(h.shape[0], self.n_vertices, 3)
        out = torch.addmm(self.bias[:, None], self.weight, h.T)  # (3N, B)
        return out.view(self.n_vertices, 3, h.shape[0]).permute(2, 0, 1)


class DisplacementNetwork(nn.Module):
    """Pose features (B, P) -> canonical displacements (B, N, 3) in metres; `architecture` in ARCHITECTURES."""

    def __init__(self, n_features: int, n_vertices: int, architecture: str = "unet",
                 widths: tuple[int, int, int] = HIDDEN_WIDTHS, dropout: float = DROPOUT):
        super().__init__()
        if architecture not in ARCHITECTURES:
            raise ValueError(f"architecture must be one of {', '.join(ARCHITECTURES)}, got {architecture!r}")
        self.architecture = architecture
        w1, w2, w3 = widths
        if architecture == "linear":
            self.head = DisplacementHead(n_features, n_vertices)
            return
        self.encoder1 = hidden_block(n_features, w1, dropout)
        self.encoder2 = hidden_block(w1, w2, dropout)
        self.bottleneck = hidden_block(w2, w3, dropout)
        skip = architecture == "unet"
        self.decoder2 = hidden_block(w3 + (w2 if skip else 0), w2, dropout)
        self.decoder1 = hidden_block(w2 + (w1 if skip else 0), w1, dropout)
        self.head = DisplacementHead(w1, n_vertices)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if self.architecture == "linear":
            return self.head(features) * OUTPUT_UNIT_M
        e1 = self.encoder1(features)
        e2 = self.encoder2(e1)
        z = self.bottleneck(e2)
        if self.architecture == "unet":
            u2 = self.decoder2(torch.cat([z, e2], dim=1))
            u1 = self.decoder1(torch.cat([u2, e1], dim=1))
        else:
            u1 = self.decoder1(self.decoder2(z))
        return self.head(u1) * OUTPUT_UNIT_M


class SomaModel(nn.Module):
    """The muscle network Psi_M and the skin-residual network Psi_S (same architecture, separate weights).

    forward(features (B, P)) -> (d_musc (B, N, 3), d_res (B, N, 3)), metres, canonical space;
    the skin displacement is D_skin = d_musc + d_res (`skin_displacement`).
    """

    def __init__(self, n_features: int, n_vertices: int, architecture: str = "unet",
                 widths: tuple[int, int, int] = HIDDEN_WIDTHS, dropout: float = DROPOUT):
        super().__init__()
        self.n_features = int(n_features)
        self.n_vertices = int(n_vertices)
        self.architecture = architecture
        self.muscle = DisplacementNetwork(n_features, n_vertices, architecture, widths, dropout)
        self.skin_residual = DisplacementNetwork(n_features, n_vertices, architecture, widths, dropout)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if features.ndim != 2 or features.shape[1] != self.n_features:
            raise ValueError(f"features must be (B, {self.n_features}), got {tuple(features.shape)}")
        return self.muscle(features), self.skin_residual(features)


def skin_displacement(d_musc: torch.Tensor, d_res: torch.Tensor) -> torch.Tensor:
    """D_skin = D_musc + D_res (paper Eq. skin residual): (B, N, 3), (B, N, 3) -> (B, N, 3)."""
    return d_musc + d_res
