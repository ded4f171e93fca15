"""A deep ensemble of 3D-convolutional force models (PyTorch, float32, CPU).

Each member maps a design's voxel channels :math:`V` (one per material, on
the canonical grid) through a convolutional encoder :math:`g_\\theta`, joins
the code with the standardised tabular features :math:`t` (design scalars and
scene: object, pose, cycle count, vacuum) and predicts a mean and a variance,

.. math::

    (\\mu, \\sigma^2) = h_\\theta\\bigl(g_\\theta(V), t\\bigr), \\qquad
    \\sigma^2 = \\operatorname{softplus}(\\cdot) + 10^{-6},

trained on standardised forces with the :math:`\\beta`-NLL loss
(Seitzer et al. 2022; :math:`\\beta = 0` is the Gaussian NLL)

.. math::

    L = \\frac1n \\sum_i \\lfloor \\sigma_i^{2\\beta} \\rfloor
        \\Bigl[\\tfrac12 \\log \\sigma_i^2 + \\frac{(y_i - \\mu_i)^2}{2 \\sigma_i^2}\\Bigr],

where :math:`\\lfloor\\cdot\\rfloor` stops the gradient. :math:`M` members
differ in their initial weights, their batch order and their grouped
validation designs (early stopping on the validation Gaussian NLL, keeping the
best epoch; on noise-free data, where the NLL of unseen designs grows without
bound as the variance shrinks, stop on the validation mean squared error
instead, ``stop_on='mse'``). The ensemble predicts the moments of the mixture (Lakshminarayanan
et al. 2017),

.. math::

    \\mu = \\frac1M \\sum_k \\mu_k, \\qquad
    \\sigma^2 = \\frac1M \\sum_k (\\sigma_k^2 + \\mu_k^2) - \\mu^2,

so disagreement between members adds to the predicted variance.

Reproducibility: each fit and predict runs with ``num_threads`` intra-op
threads, ``torch.use_deterministic_algorithms(True)`` and a forked RNG
seeded from ``seed`` (member :math:`k` uses ``seed * 1000 + k``), restoring
the caller's torch settings afterwards; the same data, parameters and thread
count give bit-identical predictions.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from surrogate.base import SurrogateModel
from surrogate.errors import SurrogateError
from surrogate.features import FeatureSpec
from surrogate.splits import validation_split

__all__ = ["DeepEnsemble", "VoxelForceNet", "beta_nll"]


class VoxelForceNet(nn.Module):
    """One member: strided 3D convolutions on the voxels, then an MLP on the code and the tabular features.

    Parameters
    ----------
    in_channels : int
        Voxel channels (materials).
    n_tabular : int
        Tabular features per row.
    channels : int
        Width :math:`c` of the first convolution; the encoder has
        :math:`c, 2c, 4c` channels at strides 2, 4, 8, pooled to a
        :math:`2 \\times 2 \\times 2` map (code length :math:`32c`).
    hidden : int
        Width of the two hidden layers of the head.
    """

    def __init__(self, in_channels: int, n_tabular: int, channels: int = 8, hidden: int = 64) -> None:
        super().__init__()
        c = channels
        self.encoder = nn.Sequential(
            nn.Conv3d(in_channels, c, 4, stride=2, padding=1), nn.GELU(),
            nn.Conv3d(c, 2 * c, 4, stride=2, padding=1), nn.GELU(),
            nn.Conv3d(2 * c, 4 * c, 3, stride=2, padding=1), nn.GELU(),
            nn.AdaptiveAvgPool3d((2, 2, 2)), nn.Flatten(),
        )
        self.head = nn.Sequential(
            nn.Linear(32 * c + n_tabular, hidden), nn.GELU(),
            nn.Linear(hidden, hidden), nn.GELU(),
            nn.Linear(hidden, 2),
        )
        self.linear = nn.Linear(n_tabular, 1, bias=False)

    def encode(self, voxels: torch.Tensor) -> torch.Tensor:
        """Codes ``(n_designs, 32c)`` of voxel channels ``(n_designs, C, nx, ny, nz)``."""
        return self.encoder(voxels)

    def forward(self, code: torch.Tensor, tabular: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and variance (standardised units) per row from its design's code and its tabular features."""
        out = self.head(torch.cat([code, tabular], dim=1))
        return out[:, 0] + self.linear(tabular)[:, 0], nn.functional.softplus(out[:, 1]) + 1e-6


def beta_nll(mean: torch.Tensor, var: torch.Tensor, y: torch.Tensor, beta: float) -> torch.Tensor:
    """The :math:`\\beta`-NLL loss (module docstring), averaged over rows."""
    nll = 0.5 * torch.log(var) + 0.5 * (y - mean) ** 2 / var
    if beta > 0:
        nll = nll * var.detach() ** beta
    return nll.mean()


@contextlib.contextmanager
def _torch_session(num_threads: int, seed: int | None = None) -> Iterator[None]:
    """Fixed threads, deterministic algorithms and a forked, seeded RNG; the caller's settings come back after."""
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(int(num_threads))
    torch.use_deterministic_algorithms(True)
    try:
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            yield
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)


class DeepEnsemble(SurrogateModel):
    """Deep ensemble of :class:`VoxelForceNet` members with mean and variance outputs.

    Parameters
    ----------
    n_members : int
        Ensemble size :math:`M`.
    channels, hidden : int
        Member widths (:class:`VoxelForceNet`).
    max_epochs : int
        Upper bound on passes over the training designs.
    patience : int
        Epochs without a better validation NLL before a member stops.
    batch_designs : int
        Designs per step; a step uses every grasp of its designs, so the
        encoder runs once per design per epoch however many grasps it has.
    lr, weight_decay : float
        AdamW step size and decoupled weight decay.
    beta : float
        :math:`\\beta` of the loss, in [0, 1].
    val_fraction : float
        Share of the training designs each member holds out for early stopping.
    stop_on : {'nll', 'mse'}
        Validation score of early stopping: Gaussian NLL, or squared error of the mean.
    seed : int
        Seed of everything random (weights, batches, validation designs).
    num_threads : int
        Torch intra-op threads during fit and predict. One is the fastest for
        these small networks on a shared CPU (more threads spin and contend).
    """

    kind = "deep_ensemble"
    state_format = "torch"

    def __init__(self, n_members: int = 5, channels: int = 8, hidden: int = 64, max_epochs: int = 200,
                 patience: int = 20, batch_designs: int = 8, lr: float = 2e-3, weight_decay: float = 1e-4,
                 beta: float = 0.5, val_fraction: float = 0.2, stop_on: str = "nll", seed: int = 0,
                 num_threads: int = 1) -> None:
        self.n_members = n_members
        self.channels = channels
        self.hidden = hidden
        self.max_epochs = max_epochs
        self.patience = patience
        self.batch_designs = batch_designs
        self.lr = lr
        self.weight_decay = weight_decay
        self.beta = beta
        self.val_fraction = val_fraction
        self.stop_on = stop_on
        self.seed = seed
        self.num_threads = num_threads

    # --- checks ------------------------------------------------------------------------
    def _check_params(self) -> None:
        ints = {"n_members": 1, "channels": 1, "hidden": 1, "max_epochs": 1, "patience": 1, "batch_designs": 1,
                "num_threads": 1}
        for name, lo in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo:
                raise SurrogateError(f"DeepEnsemble {name} = {v!r}; give an integer >= {lo}")
        if not (self.lr > 0 and self.weight_decay >= 0 and 0 <= self.beta <= 1 and 0 < self.val_fraction < 1):
            raise SurrogateError(f"DeepEnsemble needs lr > 0, weight_decay >= 0, 0 <= beta <= 1, "
                                 f"0 < val_fraction < 1; got {self.lr}, {self.weight_decay}, {self.beta}, "
                                 f"{self.val_fraction}")
        if self.stop_on not in ("nll", "mse"):
            raise SurrogateError(f"DeepEnsemble stop_on = {self.stop_on!r}; choose 'nll' or 'mse'")
        if not isinstance(self.seed, int | np.integer):
            raise SurrogateError(f"DeepEnsemble seed = {self.seed!r}; give an integer")

    def _net(self, spec: FeatureSpec, n_tabular: int) -> VoxelForceNet:
        return VoxelForceNet(spec.n_channels, n_tabular, int(self.channels), int(self.hidden))

    # --- fit ---------------------------------------------------------------------------
    def fit(self, dataset) -> DeepEnsemble:
        """Train the members on ``dataset`` (each with its own grouped validation designs)."""
        self._check_params()
        self._check_train_data(dataset, min_rows=4, min_designs=3)
        tab = dataset.tabular()
        tab_mean = tab.mean(axis=0)
        tab_scale = tab.std(axis=0)
        tab_scale = np.where(tab_scale > 1e-12 * np.maximum(1.0, np.abs(tab_mean)), tab_scale, 1.0)
        y_mean, y_scale = float(dataset.y.mean()), float(dataset.y.std())
        y_scale = y_scale if y_scale > 0 else 1.0
        tab_t = torch.from_numpy(((tab - tab_mean) / tab_scale).astype(np.float32))
        y_t = torch.from_numpy(((dataset.y - y_mean) / y_scale).astype(np.float32))
        vox_t = torch.from_numpy(np.ascontiguousarray(dataset.voxels, dtype=np.float32))
        members, history = [], []
        for k in range(int(self.n_members)):
            member_seed = int(self.seed) * 1000 + k
            with _torch_session(self.num_threads, member_seed):
                state, info = self._fit_member(dataset, tab_t, y_t, vox_t, member_seed)
            members.append(state)
            history.append({"member": k, "seed": member_seed, **info})
        self.members_ = members
        self.history_ = history
        self.tab_mean_ = tab_mean
        self.tab_scale_ = tab_scale
        self.y_mean_ = y_mean
        self.y_scale_ = y_scale
        self.std_floor_ = 1e-6 * max(float(np.std(dataset.y)), 1e-3)
        self.n_tabular_ = int(tab.shape[1])
        self.spec_ = dataset.spec
        return self

    def _fit_member(self, dataset, tab_t: torch.Tensor, y_t: torch.Tensor, vox_t: torch.Tensor,
                    member_seed: int) -> tuple[dict, dict]:
        rng = np.random.default_rng(member_seed)
        train_rows, val_rows = validation_split(dataset.groups, float(self.val_fraction), rng)
        d_index = dataset.design_index
        train_designs = np.unique(d_index[train_rows])
        val_designs = np.unique(d_index[val_rows])
        by_design = np.argsort(d_index, kind="stable")
        starts = np.searchsorted(d_index[by_design], np.arange(dataset.n_designs + 1))
        rows_of = {int(d): by_design[starts[d]:starts[d + 1]] for d in train_designs}
        net = self._net(dataset.spec, tab_t.shape[1])
        opt = torch.optim.AdamW(net.parameters(), lr=float(self.lr), weight_decay=float(self.weight_decay))
        val_local = torch.from_numpy(np.searchsorted(val_designs, d_index[val_rows]))
        val_rows_t = torch.from_numpy(val_rows)
        best, best_state, best_epoch, bad, epoch = np.inf, copy.deepcopy(net.state_dict()), 0, 0, 0
        for epoch in range(1, int(self.max_epochs) + 1):
            net.train()
            order = rng.permutation(train_designs)
            for s in range(0, order.size, int(self.batch_designs)):
                batch = np.sort(order[s:s + int(self.batch_designs)])
                rows = np.concatenate([rows_of[int(d)] for d in batch])
                local = torch.from_numpy(np.searchsorted(batch, d_index[rows]))
                rows_t = torch.from_numpy(rows)
                code = net.encode(vox_t[torch.from_numpy(batch)])
                mean, var = net(code[local], tab_t[rows_t])
                loss = beta_nll(mean, var, y_t[rows_t], float(self.beta))
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(net.parameters(), 10.0)
                opt.step()
            net.eval()
            with torch.no_grad():
                code = net.encode(vox_t[torch.from_numpy(val_designs)])
                mean, var = net(code[val_local], tab_t[val_rows_t])
                y_val = y_t[val_rows_t]
                val = float(beta_nll(mean, var, y_val, 0.0) if self.stop_on == "nll" else ((mean - y_val) ** 2).mean())
            if not np.isfinite(val):
                raise SurrogateError(f"DeepEnsemble diverged (validation {self.stop_on} {val}) at epoch {epoch}; "
                                     "lower lr")
            if val < best - 1e-4:
                best, best_state, best_epoch, bad = val, copy.deepcopy(net.state_dict()), epoch, 0
            else:
                bad += 1
                if bad >= int(self.patience):
                    break
        info = {"epochs": epoch, "best_epoch": best_epoch, f"best_val_{self.stop_on}": best,
                "val_designs": [dataset.design_ids[i] for i in val_designs]}
        return best_state, info

    # --- predict -----------------------------------------------------------------------
    def _member_predictions(self, dataset, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
        tab = ((dataset.tabular() - self.tab_mean_) / self.tab_scale_).astype(np.float32)
        tab_t = torch.from_numpy(tab)
        vox = np.ascontiguousarray(dataset.voxels, dtype=np.float32)
        idx = torch.from_numpy(dataset.design_index)
        net = self._net(self.spec_, self.n_tabular_)
        net.eval()
        means = np.empty((len(self.members_), len(dataset)), dtype=np.float64)
        variances = np.empty_like(means)
        with _torch_session(self.num_threads), torch.no_grad():
            for k, state in enumerate(self.members_):
                net.load_state_dict(state)
                code = torch.cat([net.encode(torch.from_numpy(vox[s:s + chunk])) for s in range(0, len(vox), chunk)])
                mean, var = net(code[idx], tab_t)
                means[k] = mean.double().numpy()
                variances[k] = var.double().numpy()
        return means, variances

    def predict(self, dataset) -> tuple[np.ndarray, np.ndarray]:
        """Mixture mean and standard deviation (N) of every row."""
        self._check_predict_data(dataset)
        means, variances = self._member_predictions(dataset)
        mean = means.mean(axis=0)
        var = np.maximum((variances + means**2).mean(axis=0) - mean**2, 0.0)
        std = np.maximum(np.sqrt(var) * self.y_scale_, self.std_floor_)
        return mean * self.y_scale_ + self.y_mean_, std

    # --- state -------------------------------------------------------------------------
    def export_state(self) -> tuple[dict, dict]:
        """Member weights as one flat state dict of tensors, plus the standardisation arrays."""
        self._check_fitted()
        arrays: dict[str, torch.Tensor] = {}
        for k, state in enumerate(self.members_):
            arrays.update({f"members.{k}.{name}": t.detach().clone() for name, t in state.items()})
        arrays["tab_mean"] = torch.from_numpy(np.asarray(self.tab_mean_, dtype=np.float64))
        arrays["tab_scale"] = torch.from_numpy(np.asarray(self.tab_scale_, dtype=np.float64))
        extras = {"y_mean": self.y_mean_, "y_scale": self.y_scale_, "std_floor": self.std_floor_,
                  "n_tabular": self.n_tabular_, "n_members": len(self.members_), "history": self.history_,
                  "spec": self.spec_.to_dict()}
        return extras, arrays

    @classmethod
    def from_state(cls, params: Mapping[str, Any], extras: Mapping[str, Any],
                   arrays: Mapping[str, Any]) -> DeepEnsemble:
        m = cls(**params)
        n = int(extras["n_members"])
        members = [{} for _ in range(n)]
        for key, t in arrays.items():
            if key.startswith("members."):
                _, k, name = key.split(".", 2)
                members[int(k)][name] = t
        m.spec_ = FeatureSpec.from_dict(extras["spec"])
        m.n_tabular_ = int(extras["n_tabular"])
        net = m._net(m.spec_, m.n_tabular_)
        for state in members:  # strict: a state dict that does not fit the architecture fails here
            net.load_state_dict(state, strict=True)
        m.members_ = members
        m.history_ = list(extras["history"])
        m.tab_mean_ = arrays["tab_mean"].numpy().astype(np.float64)
        m.tab_scale_ = arrays["tab_scale"].numpy().astype(np.float64)
        m.y_mean_ = float(extras["y_mean"])
        m.y_scale_ = float(extras["y_scale"])
        m.std_floor_ = float(extras["std_floor"])
        return m
