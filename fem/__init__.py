"""The finite-element layer: a scene (scene.py) and the model that evaluates a design (analysis.py), with
the grid (mesh/), physics (physics/), linear solvers (solve/), optimisation (optim/), output (output/),
fidelity levels (fidelity/), CAD export (cad/) and the grasp objects (grasp/). Imports nothing above it."""
