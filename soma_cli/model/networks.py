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

Linear path (soma's addition, `linear_path`): the mlp and unet networks may add a Linear(P -> 3N) of the
pose features to their output, D = head(u1) + W_lin r* + b_lin, zero-initialised like the head. soma train
initialises it with the closed-form linear pose correctives (soma_cli.model.linear_fit), so that training
starts from the best linear model and the network learns what a linear map of the pose cannot, under the
priors: on little data (the demo subject's 324 training frames) the U-Net alone overfits and falls behind
the closed form on held-out shots.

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

Output basis (models trained by this soma; `soma_cli.model.basis`): the head predicts values c (B, K, 3) at
K control vertices and the field is D = B c with a fixed sparse (N, K) biharmonic basis B held by SomaModel
as three buffers (CSR row pointers, column indices, values), saved with the weights. A model without a
basis (n_controls = 0) predicts every vertex directly, as models of format version 2 did.
"""

from __future__ import annotations

import numpy as np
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
    """Linear (B, n_in) -> (B, n_outputs, 3), zero-initialised; parameters in nn.Linear's layout (weight
    (3 n_outputs, n_in), bias (3 n_outputs,)). In training mode the result is stored vertex-major
    ((n_outputs, 3, B) memory, for the loss); in eval mode frame-major ((B, n_outputs, 3) memory, for LBS and
    the stores). The values are the same. n_outputs: vertices, or control vertices of an output basis."""

    def __init__(self, n_in: int, n_outputs: int):
        super().__init__()
        self.n_vertices = int(n_outputs)
        self.weight = nn.Parameter(torch.zeros(3 * self.n_vertices, n_in))
        self.bias = nn.Parameter(torch.zeros(3 * self.n_vertices))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        if not self.training:  # inference: frame-major storage, what LBS and the stores consume
            return torch.addmm(self.bias, h, self.weight.T).view(h.shape[0], self.n_vertices, 3)
        out = torch.addmm(self.bias[:, None], self.weight, h.T)  # (3N, B)
        return out.view(self.n_vertices, 3, h.shape[0]).permute(2, 0, 1)


class DisplacementNetwork(nn.Module):
    """Pose features (B, P) -> canonical displacements (B, N, 3) in metres at N outputs (vertices, or the
    control vertices of an output basis); `architecture` in ARCHITECTURES."""

    def __init__(self, n_features: int, n_vertices: int, architecture: str = "unet",
                 widths: tuple[int, int, int] = HIDDEN_WIDTHS, dropout: float = DROPOUT, linear_path: bool = False):
        super().__init__()
        if architecture not in ARCHITECTURES:
            raise ValueError(f"architecture must be one of {', '.join(ARCHITECTURES)}, got {architecture!r}")
        self.architecture = architecture
        w1, w2, w3 = widths
        if architecture == "linear":
            self.head = DisplacementHead(n_features, n_vertices)
            return
        self.linear = DisplacementHead(n_features, n_vertices) if linear_path else None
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
        out = self.head(u1)
        if self.linear is not None:
            out = out + self.linear(features)
        return out * OUTPUT_UNIT_M


class SomaModel(nn.Module):
    """The muscle network Psi_M and the skin-residual network Psi_S (same architecture, separate weights).

    forward(features (B, P)) -> (d_musc (B, N, 3), d_res (B, N, 3)), metres, canonical space;
    the skin displacement is D_skin = d_musc + d_res (`skin_displacement`).

    n_controls > 0: both networks predict K = n_controls control values and the fields are B c with the
    output basis B (N, K) of `set_basis` (buffers basis_indptr (N + 1,), basis_indices (nnz,), basis_values
    (nnz,) of a CSR matrix; basis_nnz entries).
    """

    def __init__(self, n_features: int, n_vertices: int, architecture: str = "unet",
                 widths: tuple[int, int, int] = HIDDEN_WIDTHS, dropout: float = DROPOUT, n_controls: int = 0,
                 basis_nnz: int = 0, linear_path: bool = False):
        super().__init__()
        self.n_features = int(n_features)
        self.n_vertices = int(n_vertices)
        self.n_controls = int(n_controls)
        self.architecture = architecture
        outputs = self.n_controls or self.n_vertices
        self.muscle = DisplacementNetwork(n_features, outputs, architecture, widths, dropout, linear_path)
        self.skin_residual = DisplacementNetwork(n_features, outputs, architecture, widths, dropout, linear_path)
        self._operator = None
        if self.n_controls:
            self.register_buffer("basis_indptr", torch.zeros(self.n_vertices + 1, dtype=torch.int64))
            self.register_buffer("basis_indices", torch.zeros(int(basis_nnz), dtype=torch.int64))
            self.register_buffer("basis_values", torch.zeros(int(basis_nnz), dtype=torch.float32))

    def set_basis(self, matrix) -> None:
        """Use `matrix` (scipy sparse (N, K), K = n_controls) as the output basis."""
        import scipy.sparse as sp

        csr = sp.csr_matrix(matrix, dtype=np.float32)
        csr.sort_indices()
        if csr.shape != (self.n_vertices, self.n_controls):
            raise ValueError(f"basis is {csr.shape}, the model needs ({self.n_vertices}, {self.n_controls})")
        device = self.basis_values.device
        self.basis_indptr = torch.as_tensor(csr.indptr.astype(np.int64), device=device)
        self.basis_indices = torch.as_tensor(csr.indices.astype(np.int64), device=device)
        self.basis_values = torch.as_tensor(csr.data, device=device)
        self._operator = None

    def basis_matrix(self):
        """The output basis as scipy CSR (N, K) float64, or None without one."""
        import scipy.sparse as sp

        if not self.n_controls:
            return None
        return sp.csr_matrix((self.basis_values.detach().cpu().numpy().astype(np.float64),
                              self.basis_indices.detach().cpu().numpy(), self.basis_indptr.detach().cpu().numpy()),
                             shape=(self.n_vertices, self.n_controls))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # loaded buffers replace the basis: the cached operator must be rebuilt from them
        self._operator = None
        for name in ("basis_indptr", "basis_indices", "basis_values"):
            if self.n_controls and prefix + name in state_dict:
                setattr(self, name, torch.empty_like(state_dict[prefix + name], device=getattr(self, name).device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _expand(self, controls: torch.Tensor) -> torch.Tensor:
        """Control values (B, K, 3) -> fields (B, N, 3) = B c, in the layout the head stored (vertex-major
        in training, frame-major in eval)."""
        from soma_cli.model.losses import SparseOperator

        if self._operator is None:
            self._operator = SparseOperator(self.basis_matrix())
        if self.training:  # (K, 3, B) storage -> (N, 3, B) storage
            k, b = controls.shape[1], controls.shape[0]
            out = self._operator(controls.permute(1, 2, 0).reshape(k, 3 * b))
            return out.view(self.n_vertices, 3, b).permute(2, 0, 1)
        b = controls.shape[0]
        flat = controls.permute(1, 2, 0).reshape(self.n_controls, 3 * b)
        return self._operator.matmul(flat).view(self.n_vertices, 3, b).permute(2, 0, 1).contiguous()

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if features.ndim != 2 or features.shape[1] != self.n_features:
            raise ValueError(f"features must be (B, {self.n_features}), got {tuple(features.shape)}")
        d_musc, d_res = self.muscle(features), self.skin_residual(features)
        if self.n_controls:
            return self._expand(d_musc), self._expand(d_res)
        return d_musc, d_res


def skin_displacement(d_musc: torch.Tensor, d_res: torch.Tensor) -> torch.Tensor:
    """D_skin = D_musc + D_res (paper Eq. skin residual): (B, N, 3), (B, N, 3) -> (B, N, 3)."""
    return d_musc + d_res
