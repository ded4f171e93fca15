"""What the parts of a campaign (trials, scoring, promotion, retraining) need of the campaign they serve.

:class:`loop.campaign.runner.Campaign` holds the configuration, the folder, the storage and the worker's
identity and runs the rounds; each part (:mod:`loop.campaign.trials`, :mod:`loop.campaign.scoring`,
:mod:`loop.campaign.promotion`, :mod:`loop.campaign.retraining`) is handed the campaign as this interface, so
none of them imports the runner.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from loop.campaign.config import CampaignConfig
from loop.campaign.heartbeat import StaleWatch
from loop.campaign.state import CampaignPaths


class CampaignContext(Protocol):
    """The campaign as its parts see it."""

    cfg: CampaignConfig
    paths: CampaignPaths
    say: Callable[[str], None]
    options: Any  # loop.campaign.record.ClusterOptions
    worker: dict
    session: str
    watch: StaleWatch
    poll_s: float
    retraining: Any  # loop.campaign.retraining.Retraining: Scoring seeds the registry through it

    @property
    def storage(self) -> Any:
        """The Optuna storage (opened on first use)."""

    @property
    def artifact_store(self) -> Any:
        """The artifact store, or None (one machine, journal storage)."""

    @property
    def objectives(self) -> tuple:
        """The campaign's objectives."""

    def fetch_folders(self, trials: list) -> int:
        """Bring in the run folders of trials evaluated on other machines."""


class CampaignPart:
    """A part of a campaign (trials, scoring, promotion, retraining), handed the campaign it serves.

    Parameters
    ----------
    campaign : CampaignContext
        The campaign served.
    """

    def __init__(self, campaign: CampaignContext) -> None:
        self.campaign = campaign
