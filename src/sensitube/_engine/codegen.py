"""The names of the former single module ``sensitube._engine.codegen``, now split into
the modules listed in :mod:`sensitube._engine`; kept so that code written against it
(and branches not yet merged) still imports. New code imports from the modules."""

from . import *  # noqa: F401,F403
from . import __all__  # noqa: F401
