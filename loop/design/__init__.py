"""The design space of the seeds: CPPN genomes and patterns, and the diversity of a set of designs."""
