"""Closed-loop campaigns: an Optuna-evolved CPPN genome, surrogate-guided, with lab rounds, resumable.

Modules, one idea each (Optuna, the FE model and the surrogate are imported
only where they are used):

* :mod:`loop.campaign.space`: the genome as a define-by-run search space, and back;
* :mod:`loop.campaign.config`: the strict campaign config (TOML);
* :mod:`loop.campaign.storage`: Optuna storages (journal file, RDB URL), studies and samplers;
* :mod:`loop.campaign.state`: the campaign folder, its lock and the round records;
* :mod:`loop.campaign.evaluate`: one genome optimised on a fidelity level into its run folder;
* :mod:`loop.campaign.acquisition`: scores (surrogate acquisition or prior) and measured values;
* :mod:`loop.campaign.selection`: ranking and the diverse lab batch;
* :mod:`loop.campaign.labround`: plan out, logs in, import;
* :mod:`loop.campaign.runner`: the loop and its resume rules;
* :mod:`loop.campaign.report`: ``campaign status`` and ``campaign report``.

The command line is :mod:`loop.commands.campaign` (``gripforge campaign run|status|report``).
"""

from loop.campaign.config import CampaignConfig, load_config
from loop.campaign.space import SearchSpace, TrialDesign, design_from_params, genome_from_trial, suggest_design

__all__ = ["CampaignConfig", "SearchSpace", "TrialDesign", "design_from_params", "genome_from_trial", "load_config",
           "suggest_design"]
