"""mocaptools: optimal marker sets and marker → blendshape solving for facial capture.

The data flows rig → curves → layout → capture → solve → evaluate; each step
is a module (or small package) of its own.
"""

from .curves import Curves
from .errors import MocapError, ReadError, WriteError
from .markers import MarkerTake
from .rig import Rig

__version__ = "0.1.0"

__all__ = ["Curves", "MarkerTake", "MocapError", "ReadError", "Rig", "WriteError", "__version__"]
