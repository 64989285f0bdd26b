"""cosim: a discrete-event network/control co-simulator for CACC platoons.

>>> import cosim
>>> result = cosim.run(cosim.Scenario(duration_s=5.0))
>>> result.metric("collisions")
0.0
"""

from .config import ConfigError, Scenario
from .simulate import run

__version__ = "0.1.0"
__all__ = ["Scenario", "ConfigError", "run", "Study", "run_study", "merge", "__version__"]


def __getattr__(name: str):
    # the sweep API is imported on first use (keeps `python -m cosim.sweep` free of
    # runpy's double-import warning and `import cosim` light)
    if name in ("Study", "run_study", "merge"):
        from . import sweep

        return getattr(sweep, name)
    raise AttributeError(f"module 'cosim' has no attribute {name!r}")
