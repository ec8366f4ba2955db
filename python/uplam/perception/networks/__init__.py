"""Definitions of pretrained street-segmentation networks (need the ``torch`` extra).

- :mod:`uplam.perception.networks.twinlitenet`: TwinLiteNet (drivable area + lane lines).
- :mod:`uplam.perception.networks.espnetv2`: ESPNetv2 s = 2.0 segmentation (Cityscapes).
- :mod:`uplam.perception.networks.checkpoints`: strict loading of their public checkpoints.

The package ships no weights: checkpoint paths are always arguments. Importing this package
does not import torch; its modules do.
"""
