"""The loop layer: the command line (cli.py, commands/), CPPN seeds (design/), the open-loop baseline
(baseline/), the lab (lab/) and closed-loop campaigns (campaign/)."""
