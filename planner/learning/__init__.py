"""Learned warm starts: training data from the refiner, the paper's MLPs, model cards and the report.

Modules: `features` (the paper's inputs and targets, baselines, the dynamics layer's maps), `model` (the MLP,
its safetensors artifact and a numpy forward pass), `datagen` (resumable sharded data generation), `splits`
(train / validation / test by seed, the committed test splits), `dataset` (network inputs and targets),
`train` (training, sweep), `card` (model cards), `evaluation` (accuracy and fuel), `report`,
`report_measure`, `report_figures` (reports/paper.md), `extras` (the `train` extra's check).
Serving needs only `features` and `model` (numpy); the rest needs the `train` extra for training.
"""
