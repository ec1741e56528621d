"""Learned warm starts: training data from the refiner, the paper's MLPs, model cards and the report.

Modules: `features` (the paper's inputs and targets, baselines), `datagen` (resumable sharded data
generation), `model` (the MLP, its safetensors artifact and a numpy forward pass), `train` (training,
sweep), `report` (reports/paper.md).
"""
