"""Parameters of the virtual lab, in one documented place.

Every parameter of :mod:`loop.lab.virtual` lives in :class:`VirtualLabConfig`
with its unit in its name. The defaults are a first calibration (see the
notes per field), not fitted values; override them in a TOML file with one
``[virtual_lab]`` table (``experiments/lab/virtual_lab.toml`` lists every key
with its default) and pass it to ``gripforge lab emulate --config``. Reading
is strict: an unknown key or a value out of range fails with a message that
names the key.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from datetime import datetime
from pathlib import Path
from typing import Any

from fem.config import read_table_file
from fem.grasp import defaults as grasp_defaults
from loop.errors import LoopError

#: Largest value of a float setting: anything above is a unit slip or a typo, not a lab.
_MAX_VALUE = 1e9

__all__ = ["VirtualLabConfig", "load_config"]


@dataclass(frozen=True)
class VirtualLabConfig:
    """Parameters of the virtual lab.

    Mechanics
    ---------
    stiffness_scale : float
        Multiplies every modulus of Table 2 (> 0). 1 uses the fitted linear moduli;
        larger values stand in for the strain stiffening the linear model lacks.
    collapse_contact : bool
        The collapsing chamber meets the mounting plate: surface nodes that the free vacuum
        response drives through the top face ``z = L_z`` (the port and clamp) are contact
        candidates against it (up to ``max_collapse_nodes`` clusters), in the same contact
        problem as the object. The stroke is then bounded while the blocked force is not cut.
    max_collapse_nodes : int
        Candidate cap for the collapse contact (per half gripper).
    collapse_stroke_mm : float
        An alternative, cruder bound (0: off, the default): the vacuum the structure feels
        saturates as ``P_eff = P / (1 + P s_1 / s_c)``, ``s_1`` the largest free nodal
        displacement per kPa, so no free displacement exceeds ``s_c``; this also cuts the
        blocked force.
    leak_half_ratio : float
        Vacuum supply: the gripper sees ``P = P_set / (1 + rho / leak_half_ratio)`` with
        ``rho = G / G_open`` the design's Darcy conductance relative to the empty domain's
        (``G = EL / p_port^2``). A leak of ``leak_half_ratio`` of the open conductance halves
        the vacuum; a sealed design has ``rho ~ 1e-6`` and keeps the set point. On the paper's
        domain a 50 mm^2 hole through a membrane gives ``rho ~ 0.02``; 0.001 (a hole of a few mm^2
        halves the vacuum) matches a Venturi generator's suction flow of some 10-100 L/min against
        the ~600 L/min such a hole would draw at -74 kPa.

    Contact and retention
    ---------------------
    friction_coefficient : float
        Coulomb ``mu`` between the elastomer and the printed objects.
    contact_stiffness_N_per_mm3 : float
        Penalty ``k_n``: contact pressure per mm of penetration (N/mm^2 per mm); a node with
        tributary area ``A`` is a spring ``k_n A`` in series with the gripper.
    object_lateral_compliance_mm_per_N : float
        Compliance of the object's mount across the lift direction (0: held rigidly). The object
        then moves away from an unbalanced push instead of loading one finger without limit.
        20 mm/N (0.05 N/mm, as soft as the fingers) stands for a tethered object; a stiffer mount
        lets a tilted finger act as a shelf whose force grows with the pull-out travel.
    contact_margin_mm : float
        Surface nodes closer than this to the object (undeformed, free-deformed, or along the
        pull-out) are contact candidates.
    max_contact_nodes : int
        Candidate cap per half gripper; more candidates are merged into clusters (a coarser
        contact mesh whose node carries the cluster's area). Each costs 6 solves with the factor.
    pullout_steps : int
        Object positions along the pull-out (the retention is the largest resisting force).
    pullout_travel_fraction : float
        Pull-out travel as a fraction of the object's height.
    relinearisations : int
        Extra gap linearisations per contact solve after the first (sequential linear complementarity).
    approach_clearance_mm : float
        Gap left when the grasp height is found (object raised into the gripper until it, or the
        table under it, would touch the undeformed solid).
    coin_thickness_mm : float
        The coin's thickness (the paper gives only its radius).

    Outcome, noise and wear
    -----------------------
    hold_threshold_N : float
        A grasp holding less than this failed (mode ``slip``, or ``no_contact`` without contact).
    noise_cv : float
        Repeat-to-repeat log-normal scatter of the force (sigma of ``ln F``).
    noise_floor_N : float
        Standard deviation of the additive load-cell noise.
    peak_strain_percentile : float
        Percentile of the element max-principal strains of a material taken as its peak
        (the plain maximum sits at voxel corners).
    fatigue_exponent : float
        ``b`` of the wear law ``N_f = N_1 (eps_break / eps_peak)^b``.
    fatigue_cycles_at_break : float
        ``N_1``: cycles to failure when the peak strain equals the elongation at break.
    fatigue_scatter_ln : float
        Scatter of ``ln N_f`` between grippers (one draw per design and seed).
    softening_per_decade : float
        Viscoelastic softening before failure: the force falls by
        ``softening_per_decade * min(1, eps_peak / eps_break)`` per decade of cycles.
    torn_force_factor : float
        Force of a failed (torn) gripper relative to a sound one (0: holds nothing).
    default_elongation_at_break_percent : float
        For materials without an elongation in the library.

    Log rows
    --------
    rig_id : str
    start_timestamp : str
        ISO-8601 UTC time of plan row 0 (emulated time stamps are deterministic).
    grasp_period_s : float
        Time between two grasps of the plan.
    """

    stiffness_scale: float = 1.0
    collapse_contact: bool = True
    max_collapse_nodes: int = 60
    collapse_stroke_mm: float = 0.0
    leak_half_ratio: float = 0.001
    friction_coefficient: float = 0.6
    contact_stiffness_N_per_mm3: float = grasp_defaults.CONTACT_STIFFNESS_N_PER_MM3
    object_lateral_compliance_mm_per_N: float = 20.0
    contact_margin_mm: float = grasp_defaults.CONTACT_MARGIN_MM
    max_contact_nodes: int = 120
    pullout_steps: int = 12
    pullout_travel_fraction: float = grasp_defaults.PULLOUT_TRAVEL_FRACTION
    relinearisations: int = 1
    approach_clearance_mm: float = grasp_defaults.APPROACH_CLEARANCE_MM
    coin_thickness_mm: float = grasp_defaults.COIN_THICKNESS_MM
    hold_threshold_N: float = 0.05
    noise_cv: float = 0.12
    noise_floor_N: float = 0.01
    peak_strain_percentile: float = 99.0
    fatigue_exponent: float = 6.0
    fatigue_cycles_at_break: float = 1.0
    fatigue_scatter_ln: float = 0.5
    softening_per_decade: float = 0.1
    torn_force_factor: float = 0.0
    default_elongation_at_break_percent: float = 100.0
    rig_id: str = "virtual-lab"
    start_timestamp: str = "2024-01-01T00:00:00Z"
    grasp_period_s: float = 20.0

    def __post_init__(self) -> None:
        positive = ("stiffness_scale", "leak_half_ratio", "contact_stiffness_N_per_mm3", "contact_margin_mm",
                    "pullout_travel_fraction", "coin_thickness_mm", "fatigue_cycles_at_break", "grasp_period_s",
                    "default_elongation_at_break_percent")
        non_negative = ("collapse_stroke_mm", "friction_coefficient", "object_lateral_compliance_mm_per_N",
                        "approach_clearance_mm", "hold_threshold_N",
                        "noise_cv", "noise_floor_N", "fatigue_exponent", "fatigue_scatter_ln",
                        "softening_per_decade", "torn_force_factor")
        for name in positive + non_negative:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise LoopError(f"virtual_lab.{name} = {v!r} must be a finite number")
            if (name in positive and v <= 0) or v < 0:
                raise LoopError(f"virtual_lab.{name} = {v} must be {'positive' if name in positive else '>= 0'}")
            if v > _MAX_VALUE:
                raise LoopError(f"virtual_lab.{name} = {v} is absurdly large (above {_MAX_VALUE:g}); check its units")
        if not isinstance(self.collapse_contact, bool):
            raise LoopError(f"virtual_lab.collapse_contact = {self.collapse_contact!r} must be true or false")
        for name, lo, hi in (("max_contact_nodes", 1, 100_000), ("max_collapse_nodes", 1, 100_000),
                             ("pullout_steps", 1, 10_000), ("relinearisations", 1, 100)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise LoopError(f"virtual_lab.{name} = {v!r} must be an integer in [{lo}, {hi}]")
        from loop.lab.schema import ID_PATTERN

        if not isinstance(self.rig_id, str) or not ID_PATTERN.fullmatch(self.rig_id):
            raise LoopError(f"virtual_lab.rig_id = {self.rig_id!r}: use letters, digits and . _ : / - (the log's "
                            "rig_id)")
        if not 0 < self.peak_strain_percentile <= 100:
            raise LoopError(f"virtual_lab.peak_strain_percentile = {self.peak_strain_percentile} must lie in (0, 100]")
        if self.torn_force_factor > 1:
            raise LoopError(f"virtual_lab.torn_force_factor = {self.torn_force_factor} must lie in [0, 1]")
        try:
            ts = datetime.fromisoformat(self.start_timestamp)
        except (TypeError, ValueError):
            ts = None
        if ts is None or ts.utcoffset() is None or ts.utcoffset().total_seconds() != 0:
            raise LoopError(f"virtual_lab.start_timestamp = {self.start_timestamp!r}: give ISO-8601 UTC "
                            "such as 2024-01-01T00:00:00Z")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def load_config(path: str | Path | None = None, **overrides: Any) -> VirtualLabConfig:
    """Defaults, then a TOML file's ``[virtual_lab]`` table, then keyword overrides."""
    values: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise LoopError(f"--config {p}: no such file")
        values.update(read_table_file(p, "virtual_lab", "--config", LoopError))
    values.update(overrides)
    names = {f.name for f in fields(VirtualLabConfig)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise LoopError(f"virtual_lab: unknown key(s) {unknown}; valid keys are {sorted(names)}")
    for f in fields(VirtualLabConfig):
        if f.name in values and f.type == "float" and isinstance(values[f.name], int) \
                and not isinstance(values[f.name], bool):
            values[f.name] = float(values[f.name])
    return VirtualLabConfig(**values)
