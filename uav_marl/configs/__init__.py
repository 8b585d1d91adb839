"""The YAML values of the config dataclasses, shipped inside the package so that an installed
``uav-marl`` finds them wherever it runs: ``default.yaml``, ``paper.yaml`` and ``easy.yaml``
(EnvConfig), ``train/{hybrid,triple,ep}.yaml`` (TrainConfig) and ``experiments/NAME.yaml``
(the experiment specs)."""

from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent
