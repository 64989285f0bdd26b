"""cosim: a discrete-event network/control co-simulator for CACC platoons.

>>> import cosim
>>> result = cosim.run(cosim.Scenario(duration_s=5.0))
>>> result.metric("collisions")
0.0
"""

from .config import ConfigError, Scenario
from .simulate import run
from .sweep import Study, merge, run_study

__version__ = "0.1.0"
__all__ = ["Scenario", "ConfigError", "run", "Study", "run_study", "merge", "__version__"]
