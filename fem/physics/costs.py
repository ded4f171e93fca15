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
from dataclasses import dataclass, replace

import numpy as np

from fem.analysis import Evaluation
from fem.errors import FemError

COSTS = ("compliance", "unpen", "lin", "exp")
_EXP_SPAN = 4.0
DEFAULT_PENALTY_WEIGHT = 1000.0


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
        delta = self.closing_sign * ev.output_displacement_mm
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
        delta = self.closing_sign * ev.output_displacement_mm
        d_delta = self.closing_sign * g["output_displacement"]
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
                "closing_sign": self.closing_sign, "penalty_weight": self.penalty_weight}
