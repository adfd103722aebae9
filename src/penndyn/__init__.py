"""penndyn: physics-embedded neural networks (PENN) for robot dynamics.

Modules by capability, data flowing one way: ``robots`` -> ``sim`` -> ``data`` -> ...
"""

from penndyn.errors import PenndynError

__version__ = "0.1.0"
__all__ = ["PenndynError", "__version__"]
