"""The paper's open-loop baseline: a set config (:mod:`loop.baseline.config`), the runner
(:mod:`loop.baseline.run`), its report and plots."""
