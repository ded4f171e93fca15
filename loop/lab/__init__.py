"""The grasp lab: test plans, grasp logs, their store, the virtual lab and the reports.

Modules, one idea each:

* :mod:`loop.lab.schema`: the grasp-log schema ``gripforge.grasplog/1`` and row validation;
* :mod:`loop.lab.archive`: the design archive (a folder of run folders, keyed by design id);
* :mod:`loop.lab.plan`: the paper's protocol (41 poses x 10 repeats, durability retest) as a plan file;
* :mod:`loop.lab.store`: atomic, idempotent import of logs into a campaign's log store;
* :mod:`loop.lab.objects`, :mod:`loop.lab.mechanics`, :mod:`loop.lab.contact`,
  :mod:`loop.lab.virtual` and :mod:`loop.lab.virtual_config`: the virtual lab;
* :mod:`loop.lab.response`: the actuated response of a design (the virtual lab's mechanics without an
  object), written to its run folder for the surrogate;
* :mod:`loop.lab.reports`: pose heatmaps, durability and force-versus-simulation figures;
* :mod:`loop.lab.synthetic`: crisp hand-made designs (tests, benchmarks, demonstrations).

The command line is :mod:`loop.commands.lab` (``gripforge lab plan|import|emulate|report|respond``).

Heavy modules (the FE model, matplotlib) are imported only by the modules that need them.
"""
