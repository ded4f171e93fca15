"""The grasp's default parameters: one table, read by the virtual lab and by the surrogate's contact features.

The virtual lab (:class:`loop.lab.virtual_config.VirtualLabConfig`) takes these as its
defaults and may override them per config; the surrogate's contact features
(:mod:`surrogate.contact`) describe a grasp with the same numbers, so a feature
means what the lab does by default.
"""

#: Gap left when the object is raised into the undeformed gripper (mm).
APPROACH_CLEARANCE_MM = 0.5
#: Distance within which a surface node counts as touching the object (mm).
CONTACT_MARGIN_MM = 1.5
#: Pull-out travel as a fraction of the object's height.
PULLOUT_TRAVEL_FRACTION = 0.75
#: Contact penalty per unit area (N/mm^2 per mm of penetration).
CONTACT_STIFFNESS_N_PER_MM3 = 5.0
#: Coin thickness (mm; the paper gives only its radius).
COIN_THICKNESS_MM = 3.0
