"""Dependencies of the routers: the settings, and the library held now (or a 503)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from .problems import ProblemError
from .settings import ServiceSettings
from .state import LibraryHolder, LoadedLibrary

__all__ = ["SettingsDep", "LibraryDep", "HolderDep"]


def _settings(request: Request) -> ServiceSettings:
    return request.app.state.settings


def _holder(request: Request) -> LibraryHolder:
    return request.app.state.holder


def _library(request: Request) -> LoadedLibrary:
    holder: LibraryHolder = request.app.state.holder
    lib = holder.current
    if lib is None:
        raise ProblemError("not-ready", f"no library is being served: {holder.reason}")
    return lib


SettingsDep = Annotated[ServiceSettings, Depends(_settings)]
HolderDep = Annotated[LibraryHolder, Depends(_holder)]
LibraryDep = Annotated[LoadedLibrary, Depends(_library)]
