"""The paper's cost functions (eq. 4-9) and plain compliance, with gradients.

With the closing displacement ``delta = closing_sign * D`` (mm, positive when
the gripper closes), the strain energy ``SE`` (mJ), the energy loss ``EL``
and a penalty exponent ``n > 0``:

.. math::

    \\phi_{unpen} = -\\delta / SE^{1/n},\\qquad
    \\phi_{lin} = \\phi_{unpen} + (EL - E_{id}) / B,\\qquad
    \\phi_{exp} = \\phi_{unpen} + A\\, e^{(EL - E_{id}) / B}

(the paper prints ``phi_1 / phi_2`` with ``phi_2 = 1/SE^{1/n}``, a sign
slip; the intent is a large closing displacement at a small strain energy).
Their gradients follow by the chain rule from those of ``D``, ``SE`` and
``EL``:

.. math::

    \\frac{d\\phi_{unpen}}{dx} = -\\frac{\\delta'}{SE^{1/n}}
        + \\frac{\\delta\\, SE'}{n\\, SE^{1 + 1/n}}

``compliance`` is ``SE`` itself (the benchmark problems).

Defaults for ``A``, ``B`` and ``E_id`` (``"auto"``), so that a user need not
know the Darcy model's energy scale:

* ``E_id``: the loss of the sealed reference design, every element solid
  (``r_1 = 1``): the least loss the Darcy model allows on the scene;
* linear penalty: ``B = (EL_0 - E_id) / (w |phi_unpen,0|)``, so that at the
  initial design the penalty weighs ``w`` times the unpenalised cost;
* exponential penalty: ``B = (EL_0 - E_id) / 4`` and ``A = w |phi_unpen,0| / 4``:
  at ``EL = E_id`` its slope ``A / B`` equals the linear penalty's ``1 / B``,
  so a nearly sealed design is pushed to seal exactly as hard as with
  ``phi_lin``; while the design leaks the slope grows as ``e^{(EL - E_id) / B}``
  (54 times the linear one at ``EL_0``), as steeply as the paper intends.
  The first rule, ``A = w |phi_unpen,0| / e^4`` (the same penalty as the linear
  one at the start), left the slope at sealing 14 times weaker than the linear
  one: 2 of 20 exponential designs (n = 1, 4 mm, 150 iterations) were airtight
  against 19 of 20 linear ones; of the set's first four designs 1 was airtight
  with the first rule and 4 with this one.

``EL_0`` and ``phi_unpen,0`` are taken at a reference design: the scene's
uniform design in :func:`fem.optim.optimize.optimize`, so that all starts on one
scene (the twenty CPPN patterns of a set) share ``A`` and ``B``; scaled at
each pattern instead, ``B`` varied a hundredfold across a set, because a
pattern's ``|phi_unpen,0|`` can be near zero (D = -0.01 mm). The weight
``w = penalty_weight`` defaults to 1000, a measured choice on the 4 mm gripper
(150 MMA iterations, three CPPN starts, Darcy ``eta = 0.5``): ``|phi_unpen|`` grows
from 0.06 at the uniform design to 30-50 at the end of a run, so a weight of 1
leaves the penalty negligible (0 of 20 linear designs sealed after
thresholding); with ``w = 100`` 1 of 3 sealed, with ``w = 1000`` 3 of 3, at a
smaller displacement (D -0.25 to -0.31 mm against -0.36 to -0.84 mm). The
paper's intent is airtight linear designs; give ``B`` or ``penalty_weight`` to
choose otherwise.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace

import numpy as np

from fem.analysis import Evaluation
from fem.errors import FemError
from fem.physics.darcy import ENERGY_LOSS_W_PER_MODEL_UNIT

COSTS = ("compliance", "unpen", "lin", "exp")
_EXP_SPAN = 4.0
DEFAULT_PENALTY_WEIGHT = 1000.0


_WATTS = re.compile(r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*W\s*")


def power_in_model_units(name: str, text: str) -> float:
    """A power written in watts (``'1 W'``, ``'0.5W'``, ``'2e-3 W'``) in the Darcy model's units.

    ``EL`` and the penalty parameters ``B`` and ``E_id`` are energy-loss rates. The model computes them with
    pressures in MPa and lengths in mm, which makes its number ``1 / ENERGY_LOSS_W_PER_MODEL_UNIT`` (1e-9) of the
    watts the paper prints (the derivation is at :data:`fem.physics.darcy.ENERGY_LOSS_W_PER_MODEL_UNIT`), so
    ``B = '1 W'`` is ``B = 1e-9`` in model units.
    """
    match = _WATTS.fullmatch(text)
    if match is None:
        raise FemError(f"{name} = {text!r}: give a number in the Darcy model's units, a power in watts such as "
                       f"'1 W', or leave it out for the automatic value")
    return float(match.group(1)) / ENERGY_LOSS_W_PER_MODEL_UNIT


@dataclass(frozen=True)
class CostFunction:
    """A cost of the state, with parameters.

    Parameters
    ----------
    kind : {'compliance', 'unpen', 'lin', 'exp'}
    n : float
        Strain-energy exponent, any positive real.
    A, B, E_id : float or None
        Penalty parameters; None means "resolve automatically" (see the module docstring).
    closing_sign : float
        ``delta = closing_sign * D``.
    output_scale : float
        ``|L|``, the factor between the cost's displacement term and ``D``: 1 when the cost uses ``D`` itself
        (the mean over the output nodes), the number of output nodes when it uses the paper's ``L u``, the sum
        over them (scene ``[output] cost_term = 'sum'``); then ``phi_unpen = -|L| delta / SE^{1/n}``.
    penalty_weight : float
        ``w`` of the automatic ``B`` (linear) or ``A`` (exponential): the penalty's weight
        against ``|phi_unpen|`` at the initial design (module docstring).
    """

    kind: str = "lin"
    n: float = 1.0
    A: float | None = None
    B: float | None = None
    E_id: float | None = None
    closing_sign: float = 1.0
    penalty_weight: float = DEFAULT_PENALTY_WEIGHT
    output_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in COSTS:
            raise FemError(f"cost must be one of {COSTS}, got {self.kind!r}")
        if isinstance(self.n, bool) or not (isinstance(self.n, (int, float)) and math.isfinite(self.n) and self.n > 0):
            raise FemError(f"cost n must be a positive real number (paper: 1, 2, 4), got {self.n!r}")
        for name in ("A", "B", "E_id"):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise FemError(f"cost {name} must be a finite number, or left out for the automatic value; "
                               f"got {value!r}")
            if name != "E_id" and not value > 0:
                raise FemError(f"cost {name} must be positive, got {value}")
        weight = self.penalty_weight
        if isinstance(weight, bool) or not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight > 0):
            raise FemError(f"cost penalty_weight must be a positive number (default {DEFAULT_PENALTY_WEIGHT:g}), "
                           f"got {weight!r}")
        if not (math.isfinite(self.output_scale) and self.output_scale > 0):
            raise FemError(f"cost output_scale must be a positive number (|L|), got {self.output_scale!r}")

    @property
    def needs_output(self) -> bool:
        return self.kind != "compliance"

    @property
    def needs_energy_loss(self) -> bool:
        return self.kind in ("lin", "exp")

    @property
    def gradients(self) -> tuple[str, ...]:
        if self.kind == "compliance":
            return ("strain_energy", "volume")
        base = ("strain_energy", "output_displacement", "volume")
        return base + (("energy_loss",) if self.needs_energy_loss else ())

    def unpenalised(self, ev: Evaluation) -> float:
        delta = self.output_scale * self.closing_sign * ev.output_displacement_mm
        return -delta / ev.strain_energy_mJ ** (1.0 / self.n)

    def resolve(self, initial: Evaluation, sealed_loss: float | None,
                reference: Evaluation | None = None) -> CostFunction:
        """Fill in the automatic ``A``, ``B`` and ``E_id``.

        ``reference`` is the state the automatic penalty is scaled at: its loss
        ``EL_ref`` and unpenalised cost ``phi_unpen,ref`` set ``B`` (and ``A``);
        the optimiser passes the scene's uniform design, so that every start on
        a scene (every CPPN pattern of a set) gets the same parameters, as in
        the paper's sets. Without it the initial design is the reference.
        """
        if self.needs_output and not initial.strain_energy_mJ > 0:
            raise FemError("cost: at the initial design the strain energy is not positive, so -D/SE^(1/n) is "
                           "undefined; does the scene load the structure (a non-zero pressure or load)?")
        if not self.needs_energy_loss:
            return self
        e_id = self.E_id if self.E_id is not None else sealed_loss
        if e_id is None:
            raise FemError("cost E_id is 'auto' but no sealed reference loss was given")
        ref = initial if reference is None else reference
        span = ref.energy_loss - e_id
        if not span > 0:
            span = max(abs(ref.energy_loss), 1e-300)
        scale = self.penalty_weight * max(abs(self.unpenalised(ref)), 1e-12)
        if self.kind == "lin":
            b = self.B if self.B is not None else span / scale
            return replace(self, B=b, E_id=e_id)
        b = self.B if self.B is not None else span / _EXP_SPAN
        a = self.A if self.A is not None else scale / _EXP_SPAN
        return replace(self, A=a, B=b, E_id=e_id)

    def value_and_gradient(self, ev: Evaluation) -> tuple[float, np.ndarray]:
        """Cost and its gradient with respect to the design variables (shape ``(m, nel)``)."""
        g = ev.gradients
        se = ev.strain_energy_mJ
        if self.kind == "compliance":
            return se, g["strain_energy"]
        if not se > 0:
            raise FemError("cost: the strain energy is not positive, so SE^(1/n) is undefined (no load?)")
        delta = self.output_scale * self.closing_sign * ev.output_displacement_mm
        d_delta = self.output_scale * self.closing_sign * g["output_displacement"]
        s = se ** (1.0 / self.n)
        value = -delta / s
        grad = -d_delta / s + delta / (self.n * se * s) * g["strain_energy"]
        if self.kind == "unpen":
            return value, grad
        if self.B is None or self.E_id is None or (self.kind == "exp" and self.A is None):
            raise FemError("cost parameters are unresolved: call resolve() with the initial design first")
        z = (ev.energy_loss - self.E_id) / self.B
        if self.kind == "lin":
            return value + z, grad + g["energy_loss"] / self.B
        if z > 700:
            raise FemError(f"cost exp: exponent (EL - E_id)/B = {z:.3g} overflows; increase B")
        pen = self.A * math.exp(z)
        return value + pen, grad + pen / self.B * g["energy_loss"]

    def magnitude(self, ev: Evaluation) -> float:
        """Sum of the absolute values of the cost's terms: a scale that does not cancel.

        (With the automatic ``B`` of the linear penalty the two terms of
        ``phi_lin`` cancel at the start by design, so the cost itself is no scale.)
        """
        if self.kind == "compliance":
            return abs(ev.strain_energy_mJ)
        total = abs(self.unpenalised(ev))
        if self.kind == "lin":
            total += abs((ev.energy_loss - self.E_id) / self.B)
        elif self.kind == "exp":
            total += abs(self.A * math.exp((ev.energy_loss - self.E_id) / self.B))
        return total

    def parameters(self) -> dict:
        return {"kind": self.kind, "n": self.n, "A": self.A, "B": self.B, "E_id": self.E_id,
                "closing_sign": self.closing_sign, "penalty_weight": self.penalty_weight,
                "output_scale": self.output_scale}


#: The paper's cost as its Table 1 prints it (docs/method.md, "the paper reading"): a least-squares fit of the 14
#: printed rows gives ``phi = -4.97 |D| / SE + 1.00 EL[W] - 0.54`` (rms 0.10), so ``L u = 5 D`` (``L`` sums five
#: output nodes, ``D`` is their mean), ``B = 1 W`` and ``E_id`` about 0 W.
PAPER_OUTPUT_NODES = 5
PAPER_B_W = 1.0
PAPER_E_ID_W = 0.0
#: ``|D| / SE`` of the paper's 14 linear designs, mm/mJ (Table 1: 12.1 to 23.6)
PAPER_D_OVER_SE = (12.08, 23.56)


def paper_cost(kind: str, n: float, closing_mm: float, structural_se_mJ: float, energy_loss_W: float) -> float | None:
    """The paper's cost of a design, as its Table 1 defines it, whatever the scene's own cost.

    .. math::

        \\phi_{unpen} = -5\\, \\delta / SE^{1/n},\\qquad
        \\phi_{lin} = \\phi_{unpen} + (EL - E_{id}) / B

    with ``delta`` the closing displacement (mm, positive closes), ``SE = u^T K u`` of the structure alone (mJ,
    no output spring), ``EL`` in W, ``B = 1 W`` and ``E_id = 0 W`` (:data:`PAPER_OUTPUT_NODES`, :data:`PAPER_B_W`).
    None for ``'exp'`` (the paper gives neither its ``A`` nor its ``B``) and ``'compliance'``, or when
    ``SE`` is not positive.
    """
    if kind not in ("unpen", "lin") or not structural_se_mJ > 0:
        return None
    value = -PAPER_OUTPUT_NODES * closing_mm / structural_se_mJ ** (1.0 / n)
    if kind == "lin":
        value += (energy_loss_W - PAPER_E_ID_W) / PAPER_B_W
    return float(value)
