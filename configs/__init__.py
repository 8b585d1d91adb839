"""The YAML values of the config dataclasses. They live in ``configs/`` at the top of the checkout and
are installed as the package ``uav_marl.configs`` (``package-dir`` in pyproject.toml), so that an
installed ``uav-marl`` finds them wherever it runs: ``default.yaml``, ``paper.yaml`` and ``easy.yaml``
(EnvConfig), ``train/{hybrid,triple,ep}.yaml`` (TrainConfig) and ``experiments/NAME.yaml``
(the experiment specs)."""

from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent
