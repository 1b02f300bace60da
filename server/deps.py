"""Dependencies of the routers: the settings, and the library held now (or a 503).

The library is taken from the holder once per request, here: a reload that swaps the
holder's library meanwhile does not change the one a request is answered from, and the
checksum the answer names is that library's. The dependencies are coroutines, so FastAPI
runs them on the event loop instead of sending each to a worker thread.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from .observe import CHECKSUM_KEY
from .problems import ProblemError
from .settings import ServiceSettings
from .state import LibraryHolder, LoadedLibrary

__all__ = ["SettingsDep", "LibraryDep", "HolderDep"]


async def _settings(request: Request) -> ServiceSettings:
    return request.app.state.settings


async def _holder(request: Request) -> LibraryHolder:
    return request.app.state.holder


async def _library(request: Request) -> LoadedLibrary:
    holder: LibraryHolder = request.app.state.holder
    lib = holder.current  # read once: this request is answered from this library
    if lib is None:
        raise ProblemError("not-ready", f"no library is being served: {holder.reason}")
    request.scope[CHECKSUM_KEY] = lib.checksum
    return lib


SettingsDep = Annotated[ServiceSettings, Depends(_settings)]
HolderDep = Annotated[LibraryHolder, Depends(_holder)]
LibraryDep = Annotated[LoadedLibrary, Depends(_library)]
