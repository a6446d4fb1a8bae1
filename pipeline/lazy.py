"""Heavy libraries imported when first used, not when the module that uses them is.

OpenCV, SciPy and Matplotlib take 20–70 MB each once imported. Every stage module is imported
by the API (for the stage catalogue and its constants) although only a job or a request that
draws, fits or decodes calls into them; an idle ``helixlab serve`` should not hold them (issue
14), nor ``helixlab --help`` wait for them. A module says ``cv2 = lazy("cv2")`` where it said
``import cv2`` and reads ``cv2.imencode`` as before: the import happens at the first attribute
read, in whichever thread makes it (Python's import lock makes that safe). What a module did
to the library right after importing it (a log level) goes in ``configure``, which runs once,
before the first attribute is handed out.
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable
from types import ModuleType
from typing import Any


class _LazyModule:
    """A stand-in for the module ``name`` that imports it at the first attribute read and
    keeps each attribute it hands out (functions, classes and constants, which the module
    does not rebind)."""

    def __init__(self, name: str, configure: Callable[[ModuleType], None] | None) -> None:
        self._name = name
        self._configure = configure
        self._lock = threading.Lock()

    def __getattr__(self, attribute: str) -> Any:
        # only called for what is not kept yet: the first read of each attribute
        module = importlib.import_module(self._name)
        if self._configure is not None:
            with self._lock:
                if self._configure is not None:
                    self._configure(module)
                    self._configure = None
        value = getattr(module, attribute)
        setattr(self, attribute, value)
        return value

    def __repr__(self) -> str:
        return f"<module {self._name!r}, imported when first used>"


def lazy(name: str, configure: Callable[[ModuleType], None] | None = None) -> Any:
    """The module ``name`` (dotted, ``"scipy.stats"``), imported when first used, and then
    given to ``configure`` (once).

    Examples
    --------
    >>> import sys
    >>> sys.modules.pop("colorsys", None) and None
    >>> colorsys = lazy("colorsys")
    >>> "colorsys" in sys.modules
    False
    >>> colorsys.rgb_to_hsv(1.0, 0.0, 0.0)
    (0.0, 1.0, 1.0)
    >>> "colorsys" in sys.modules
    True
    """
    return _LazyModule(name, configure)
