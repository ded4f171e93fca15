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
validation designs (early stopping on the validation mean squared error of the
predicted mean, keeping the best epoch; ``stop_on='nll'`` stops on the
validation NLL instead, which stops earlier: on the 100 baseline designs with
the response features, design-grouped 5-fold R^2 0.591 on average over four
seeds against 0.648 on the MSE, which was ahead on every seed; the variances
are left to the interval calibration, :mod:`surrogate.calibration`). The
ensemble predicts the moments of the mixture (Lakshminarayanan et al. 2017),

.. math::

    \\mu = \\frac1M \\sum_k \\mu_k, \\qquad
    \\sigma^2 = \\frac1M \\sum_k (\\sigma_k^2 + \\mu_k^2) - \\mu^2,

so disagreement between members adds to the predicted variance.

Hurdle likelihood (``likelihood='hurdle'``). Most grasps of most designs hold
nothing (the lab logs the noise floor of its load cell), so a member may
instead predict the probability :math:`\\pi = \\operatorname{sigmoid}(\\ell)`
that a grasp holds (:math:`F > F_h`, ``hold_threshold_N``) and the mean and
variance of the force given that it holds, standardised over the holding
training grasps (:math:`F = a + b z`, :math:`z \\sim N(\\mu, \\sigma^2)`):

.. math::

    L = \\frac1n \\sum_i \\mathrm{BCE}(\\ell_i, h_i)
        + \\frac{1}{n_h} \\sum_{i: h_i} \\lfloor \\sigma_i^{2\\beta} \\rfloor
          \\Bigl[\\tfrac12 \\log \\sigma_i^2 + \\frac{(z_i - \\mu_i)^2}{2 \\sigma_i^2}\\Bigr].

Its predictive moments mix the holding part with the empirical moments
:math:`m_0, s_0` of the failed training grasps:

.. math::

    E[F] = \\pi (a + b\\mu) + (1 - \\pi) m_0, \\qquad
    E[F^2] = \\pi \\bigl((a + b\\mu)^2 + b^2\\sigma^2\\bigr) + (1 - \\pi) s_0,

and the ensemble mixes these moments over its members as above. (A
log-normal holding part, the lab's noise model, was tried first: its mean
:math:`e^{\\mu + \\sigma^2/2}` blew up on designs unlike the training ones,
R^2 -1.24 against the Gaussian ensemble's 0.47 on 180 campaign designs.)

Reproducibility: each fit runs with ``num_threads`` intra-op threads,
``torch.use_deterministic_algorithms(True)`` and a forked RNG seeded from
``seed`` (member :math:`k` uses ``seed * 1000 + k``), each predict with
``num_threads`` threads (its CPU kernels are deterministic without the
switch), restoring the caller's torch settings afterwards; the same data,
parameters and thread count give bit-identical predictions.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from surrogate._fitted import fitted, restored, shared_extras
from surrogate.base import SurrogateModel
from surrogate.errors import SurrogateError
from surrogate.features import FeatureSpec
from surrogate.splits import validation_split

__all__ = ["LIKELIHOODS", "DeepEnsemble", "VoxelForceNet", "beta_nll", "hurdle_loss"]

#: Likelihoods of a member's output (module docstring).
LIKELIHOODS = ("gaussian", "hurdle")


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
        map of ``pooled`` cells (default :math:`2 \\times 2 \\times 2`: code length :math:`32c`).
    hidden : int
        Width of the two hidden layers of the head.
    pooled : tuple of int
        Cells ``(x, y, z)`` of the pooled map: more keep more of the spatial layout.
    n_out : int
        Outputs per row, the variance last: 2 (mean, variance) or 3 (hold logit, mean, variance of the
        hurdle likelihood). The outputs before the variance also get a linear term of the tabular features.
    """

    def __init__(self, in_channels: int, n_tabular: int, channels: int = 8, hidden: int = 64,
                 n_out: int = 2, pooled: tuple[int, int, int] = (2, 2, 2)) -> None:
        super().__init__()
        c = channels
        self.encoder = nn.Sequential(
            nn.Conv3d(in_channels, c, 4, stride=2, padding=1), nn.GELU(),
            nn.Conv3d(c, 2 * c, 4, stride=2, padding=1), nn.GELU(),
            nn.Conv3d(2 * c, 4 * c, 3, stride=2, padding=1), nn.GELU(),
            nn.AdaptiveAvgPool3d(tuple(int(n) for n in pooled)), nn.Flatten(),
        )
        self.head = nn.Sequential(
            nn.Linear(4 * c * int(np.prod(pooled)) + n_tabular, hidden), nn.GELU(),
            nn.Linear(hidden, hidden), nn.GELU(),
            nn.Linear(hidden, n_out),
        )
        self.linear = nn.Linear(n_tabular, n_out - 1, bias=False)

    def encode(self, voxels: torch.Tensor) -> torch.Tensor:
        """Codes ``(n_designs, 4c * prod(pooled))`` of voxel channels ``(n_designs, C, nx, ny, nz)``."""
        return self.encoder(voxels)

    def forward(self, code: torch.Tensor, tabular: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Per row from its design's code and its tabular features: ``(mean, variance)`` in standardised units,
        or ``(hold logit, mean, variance)`` with ``n_out = 3``."""
        out = self.head(torch.cat([code, tabular], dim=1))
        first = out[:, :-1] + self.linear(tabular)
        return (*first.unbind(dim=1), nn.functional.softplus(out[:, -1]) + 1e-6)


def beta_nll(mean: torch.Tensor, var: torch.Tensor, y: torch.Tensor, beta: float) -> torch.Tensor:
    """The :math:`\\beta`-NLL loss (module docstring), averaged over rows."""
    nll = 0.5 * torch.log(var) + 0.5 * (y - mean) ** 2 / var
    if beta > 0:
        nll = nll * var.detach() ** beta
    return nll.mean()


def hurdle_loss(logit: torch.Tensor, mean: torch.Tensor, var: torch.Tensor, z: torch.Tensor, held: torch.Tensor,
                beta: float) -> torch.Tensor:
    """The hurdle loss (module docstring): BCE of holding over all rows plus the :math:`\\beta`-NLL of the
    standardised force ``z`` over the holding rows (``held`` 1.0, else 0.0)."""
    loss = nn.functional.binary_cross_entropy_with_logits(logit, held)
    n_held = held.sum()
    if n_held > 0:
        nll = 0.5 * torch.log(var) + 0.5 * (z - mean) ** 2 / var
        if beta > 0:
            nll = nll * var.detach() ** beta
        loss = loss + (nll * held).sum() / n_held
    return loss


@contextlib.contextmanager
def _torch_session(num_threads: int, seed: int | None = None, deterministic: bool = True) -> Iterator[None]:
    """Fixed threads, deterministic algorithms (unless told not to) and a forked, seeded RNG; the caller's settings
    come back after.

    Inference leaves the switch alone (``deterministic=False``): its CPU kernels (convolution, linear, pooling
    forward) are deterministic anyway, and the first switch imports ``torch._inductor`` (about 1.6 s), a
    quarter of the time to predict 1,000 designs.
    """
    threads, was_deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(int(num_threads))
    if deterministic:
        torch.use_deterministic_algorithms(True)
    try:
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            yield
    finally:
        torch.set_num_threads(threads)
        if deterministic:
            torch.use_deterministic_algorithms(was_deterministic)


class DeepEnsemble(SurrogateModel):
    """Deep ensemble of :class:`VoxelForceNet` members with mean and variance outputs.

    Parameters
    ----------
    n_members : int
        Ensemble size :math:`M`.
    channels, hidden : int
        Member widths (:class:`VoxelForceNet`).
    pooled : sequence of 3 int, optional
        Cells of the encoder's pooled map (:class:`VoxelForceNet`); default ``(2, 2, 2)``.
    max_epochs : int
        Upper bound on passes over the training designs.
    patience : int
        Epochs without a better validation score (``stop_on``) before a member stops.
    batch_designs : int
        Designs per step; a step uses every grasp of its designs, so the
        encoder runs once per design per epoch however many grasps it has.
    lr, weight_decay : float
        AdamW step size and decoupled weight decay.
    beta : float
        :math:`\\beta` of the loss, in [0, 1].
    val_fraction : float
        Share of the training designs each member holds out for early stopping.
    stop_on : {'mse', 'nll'}
        Validation score of early stopping: the squared error of the predicted mean force, or the
        likelihood's NLL (for the hurdle, its loss at :math:`\\beta = 0`).
    likelihood : {'gaussian', 'hurdle'}
        A Gaussian on the force, or the hurdle of the module docstring (hold or not, then the force).
    hold_threshold_N : float
        :math:`F_h` of the hurdle: a grasp with more force held (the virtual lab's default threshold).
    seed : int
        Seed of everything random (weights, batches, validation designs).
    num_threads : int
        Torch intra-op threads during fit and predict. One is the fastest for
        these small networks on a shared CPU (more threads spin and contend).
    """

    kind = "deep_ensemble"
    state_format = "torch"

    def __init__(self, n_members: int = 5, channels: int = 8, hidden: int = 64,
                 pooled: Sequence[int] | None = None, max_epochs: int = 200, patience: int = 20,
                 batch_designs: int = 8, lr: float = 2e-3, weight_decay: float = 1e-4,
                 beta: float = 0.5, val_fraction: float = 0.2, stop_on: str = "mse", likelihood: str = "gaussian",
                 hold_threshold_N: float = 0.05, seed: int = 0, num_threads: int = 1) -> None:
        self.n_members = n_members
        self.channels = channels
        self.hidden = hidden
        self.pooled = pooled
        self.max_epochs = max_epochs
        self.patience = patience
        self.batch_designs = batch_designs
        self.lr = lr
        self.weight_decay = weight_decay
        self.beta = beta
        self.val_fraction = val_fraction
        self.stop_on = stop_on
        self.likelihood = likelihood
        self.hold_threshold_N = hold_threshold_N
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
        pooled = list(self._pooled) if isinstance(self._pooled, tuple | list) else []
        if len(pooled) != 3 or not all(isinstance(n, int | np.integer) and not isinstance(n, bool) and n >= 1
                                       for n in pooled):
            raise SurrogateError(f"DeepEnsemble pooled = {self.pooled!r}; give 3 cell counts >= 1, e.g. [2, 2, 4]")
        if self.likelihood not in LIKELIHOODS:
            raise SurrogateError(f"DeepEnsemble likelihood = {self.likelihood!r}; choose one of {LIKELIHOODS}")
        if not (isinstance(self.hold_threshold_N, int | float) and np.isfinite(self.hold_threshold_N)
                and self.hold_threshold_N >= 0):
            raise SurrogateError(f"DeepEnsemble hold_threshold_N = {self.hold_threshold_N!r}; give a force >= 0 (N)")
        if not isinstance(self.seed, int | np.integer):
            raise SurrogateError(f"DeepEnsemble seed = {self.seed!r}; give an integer")

    @property
    def _pooled(self) -> Any:
        return (2, 2, 2) if self.pooled is None else self.pooled

    @property
    def _hurdle(self) -> bool:
        return self.likelihood == "hurdle"

    def _net(self, spec: FeatureSpec, n_tabular: int) -> VoxelForceNet:
        return VoxelForceNet(spec.n_channels, n_tabular, int(self.channels), int(self.hidden), 3 if self._hurdle else 2,
                             tuple(int(n) for n in self._pooled))

    # --- fit ---------------------------------------------------------------------------
    def fit(self, dataset) -> DeepEnsemble:
        """Train the members on ``dataset`` (each with its own grouped validation designs)."""
        self._check_params()
        self._check_train_data(dataset, min_rows=4, min_designs=3)
        tab = dataset.tabular()
        tab_mean = tab.mean(axis=0)
        tab_scale = tab.std(axis=0)
        tab_scale = np.where(tab_scale > 1e-12 * np.maximum(1.0, np.abs(tab_mean)), tab_scale, 1.0)
        y = np.asarray(dataset.y, dtype=np.float64)
        held = y > float(self.hold_threshold_N)
        # standardised over every grasp, or (hurdle) over the holding ones
        fit_rows = held if self._hurdle and held.sum() >= 2 else np.ones(y.size, dtype=bool)
        y_mean, y_scale = float(y[fit_rows].mean()), float(y[fit_rows].std())
        self.y_mean_, self.y_scale_ = y_mean, (y_scale if y_scale > 0 else 1.0)
        failed = y[~held]
        self.fail_moments_ = [float(failed.mean()), float((failed**2).mean())] if failed.size else [0.0, 0.0]
        tab_t = torch.from_numpy(((tab - tab_mean) / tab_scale).astype(np.float32))
        z = (y - self.y_mean_) / self.y_scale_
        targets = (torch.from_numpy(np.where(held, z, 0.0) if self._hurdle else z).float(),
                   torch.from_numpy(held.astype(np.float32)), torch.from_numpy(y.astype(np.float32)))
        vox_t = torch.from_numpy(np.ascontiguousarray(dataset.voxels, dtype=np.float32))
        members, history = [], []
        for k in range(int(self.n_members)):
            member_seed = int(self.seed) * 1000 + k
            with _torch_session(self.num_threads, member_seed):
                state, info = self._fit_member(dataset, tab_t, targets, vox_t, member_seed)
            members.append(state)
            history.append({"member": k, "seed": member_seed, **info})
        self.members_ = members
        self.history_ = history
        self.tab_mean_ = tab_mean
        self.tab_scale_ = tab_scale
        self.n_tabular_ = int(tab.shape[1])
        return fitted(self, dataset, dataset.y)

    def _loss(self, out: tuple[torch.Tensor, ...], targets: tuple[torch.Tensor, ...], rows: torch.Tensor,
              beta: float) -> torch.Tensor:
        """The training loss of outputs ``out`` of rows ``rows`` (Gaussian beta-NLL, or the hurdle loss)."""
        z, held, _ = targets
        if self._hurdle:
            return hurdle_loss(*out, z[rows], held[rows], beta)
        return beta_nll(*out, z[rows], beta)

    def _moments(self, out: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        """Predictive mean and variance (N, N^2) of one member's outputs (module docstring)."""
        if not self._hurdle:
            mean, var = out
            return mean * self.y_scale_ + self.y_mean_, var * self.y_scale_**2
        logit, mu, var = out
        p = torch.sigmoid(logit)
        held_mean = self.y_mean_ + self.y_scale_ * mu
        m0, s0 = self.fail_moments_
        mean = p * held_mean + (1.0 - p) * m0
        second = p * (held_mean**2 + self.y_scale_**2 * var) + (1.0 - p) * s0
        return mean, torch.clamp(second - mean**2, min=0.0)

    def _fit_member(self, dataset, tab_t: torch.Tensor, targets: tuple[torch.Tensor, ...], vox_t: torch.Tensor,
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
                loss = self._loss(net(code[local], tab_t[rows_t]), targets, rows_t, float(self.beta))
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(net.parameters(), 10.0)
                opt.step()
            net.eval()
            with torch.no_grad():
                code = net.encode(vox_t[torch.from_numpy(val_designs)])
                out = net(code[val_local], tab_t[val_rows_t])
                if self.stop_on == "nll":
                    val = float(self._loss(out, targets, val_rows_t, 0.0))
                elif self._hurdle:
                    val = float(((self._moments(out)[0] - targets[2][val_rows_t]) ** 2).mean())
                else:
                    val = float(((out[0] - targets[0][val_rows_t]) ** 2).mean())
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
        """Every member's predictive mean and variance (N, N^2), ``(n_members, n_rows)`` each."""
        tab = ((dataset.tabular() - self.tab_mean_) / self.tab_scale_).astype(np.float32)
        tab_t = torch.from_numpy(tab)
        vox = np.ascontiguousarray(dataset.voxels, dtype=np.float32)
        idx = torch.from_numpy(dataset.design_index)
        net = self._net(self.spec_, self.n_tabular_)
        net.eval()
        means = np.empty((len(self.members_), len(dataset)), dtype=np.float64)
        variances = np.empty_like(means)
        with _torch_session(self.num_threads, deterministic=False), torch.no_grad():
            for k, state in enumerate(self.members_):
                net.load_state_dict(state)
                code = torch.cat([net.encode(torch.from_numpy(vox[s:s + chunk])) for s in range(0, len(vox), chunk)])
                mean, var = self._moments(tuple(t.double() for t in net(code[idx], tab_t)))
                means[k] = mean.numpy()
                variances[k] = var.numpy()
        return means, variances

    def _predict(self, dataset) -> tuple[np.ndarray, np.ndarray]:
        """Mixture mean and standard deviation (N) of every row."""
        self._check_predict_data(dataset)
        means, variances = self._member_predictions(dataset)
        mean = means.mean(axis=0)
        var = variances.mean(axis=0) + ((means - mean) ** 2).mean(axis=0)  # the mixture's, stably
        return mean, np.maximum(np.sqrt(var), self.std_floor_)

    # --- state -------------------------------------------------------------------------
    def export_state(self) -> tuple[dict, dict]:
        """Member weights as one flat state dict of tensors, plus the standardisation arrays."""
        self._check_fitted()
        arrays: dict[str, torch.Tensor] = {}
        for k, state in enumerate(self.members_):
            arrays.update({f"members.{k}.{name}": t.detach().clone() for name, t in state.items()})
        arrays["tab_mean"] = torch.from_numpy(np.asarray(self.tab_mean_, dtype=np.float64))
        arrays["tab_scale"] = torch.from_numpy(np.asarray(self.tab_scale_, dtype=np.float64))
        extras = {"y_mean": self.y_mean_, "y_scale": self.y_scale_, "fail_moments": list(self.fail_moments_),
                  "n_tabular": self.n_tabular_, "n_members": len(self.members_), "history": self.history_,
                  **shared_extras(self)}
        return extras, arrays

    @classmethod
    def from_state(cls, params: Mapping[str, Any], extras: Mapping[str, Any],
                   arrays: Mapping[str, Any]) -> DeepEnsemble:
        m = restored(cls, params, extras)
        n = int(extras["n_members"])
        members = [{} for _ in range(n)]
        for key, t in arrays.items():
            if key.startswith("members."):
                _, k, name = key.split(".", 2)
                members[int(k)][name] = t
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
        # models saved before the hurdle likelihood are Gaussian, whose moments do not use it
        m.fail_moments_ = [float(v) for v in extras.get("fail_moments", (0.0, 0.0))]
        return m
