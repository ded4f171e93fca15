"""The virtual lab and the surrogate's contact features describe a grasp with the same default numbers."""

from __future__ import annotations

import surrogate.contact as contact
from fem.grasp import defaults
from loop.lab.virtual_config import VirtualLabConfig


def test_the_lab_and_the_contact_features_share_one_table_of_defaults() -> None:
    lab = VirtualLabConfig()
    pairs = [(lab.approach_clearance_mm, contact.CLEARANCE_MM, defaults.APPROACH_CLEARANCE_MM),
             (lab.contact_margin_mm, contact.MARGIN_MM, defaults.CONTACT_MARGIN_MM),
             (lab.pullout_travel_fraction, contact.TRAVEL_FRACTION, defaults.PULLOUT_TRAVEL_FRACTION),
             (lab.contact_stiffness_N_per_mm3, contact.CONTACT_STIFFNESS, defaults.CONTACT_STIFFNESS_N_PER_MM3),
             (lab.coin_thickness_mm, contact.COIN_THICKNESS_MM, defaults.COIN_THICKNESS_MM)]
    assert all(a == b == c for a, b, c in pairs), pairs
