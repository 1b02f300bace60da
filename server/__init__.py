"""The trajectory service: FastAPI over a stance library, and the ``hopper-serve`` command.

Layout: :mod:`.settings` (one settings object), :mod:`.state` (the library held in
memory), :mod:`.schemas` (every HTTP schema), :mod:`.problems` (every error as
problem+json), :mod:`.service` (the service layer), :mod:`.routes` (one thin router per
resource), :mod:`.app` (the factory) and :mod:`.cli` (``hopper-serve``).
"""

from .app import create_app
from .settings import ServiceSettings

__all__ = ["create_app", "ServiceSettings"]
