"""A stand-in for ``torchvision`` where the real one cannot be imported beside this torch build.

Only what HorizonNet's ``model.py`` asks of it: a version string, ``models.resnet50`` (the
torchvision architecture, zero padding, random weights) and the weight enum names. It lets
``benchmarks/horizonnet_worker.py`` time HorizonNet on the same torch build as u2rle; the
worker says in its ready line whether the real torchvision or this one was used.
"""

from . import models

__version__ = "0.28.0"
SHIM = True
__all__ = ["models"]
