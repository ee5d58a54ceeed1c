"""Where mjdrift's data lives: the MJCF models and the shipped primitive libraries.

In a checkout (or an editable install) they are the top-level ``models/`` and ``primitives/``
folders beside the package; a wheel carries copies of both inside the package, under
``mjdrift/_data/``. Outputs never go into either: runs write under the current directory and
a calibration of an installed copy defaults to the user's data directory.
"""

from __future__ import annotations

import importlib.resources
import os
from pathlib import Path

_PACKAGE_DATA = "_data"
_CHECKOUT_ROOT = Path(__file__).resolve().parent.parent


class ResourceError(FileNotFoundError):
    """A data folder mjdrift needs is missing from this installation."""


def _data_dir(name: str) -> Path:
    packaged = Path(str(importlib.resources.files("mjdrift"))) / _PACKAGE_DATA / name
    if packaged.is_dir():
        return packaged
    checkout = _CHECKOUT_ROOT / name
    if checkout.is_dir():
        return checkout
    raise ResourceError(f"mjdrift's {name}/ folder is missing (looked in {packaged} and "
                        f"{checkout}): reinstall mjdrift (pip install mjdrift, or pip install "
                        f"-e . in a checkout)")


def is_installed_copy() -> bool:
    """True when mjdrift runs from a wheel (its data inside the package), False in a checkout."""
    return (Path(str(importlib.resources.files("mjdrift"))) / _PACKAGE_DATA).is_dir()


def models_dir() -> Path:
    """The folder of ``rc_car.xml`` and ``scene.xml``."""
    return _data_dir("models")


def shipped_library_dir() -> Path:
    """The shipped, calibrated primitive library (``primitives/``)."""
    return _data_dir("primitives")


def user_data_dir() -> Path:
    """Where an installed copy writes what it builds by default: ``$XDG_DATA_HOME/mjdrift``
    (``~/.local/share/mjdrift``)."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "mjdrift"


def user_cache_dir() -> Path:
    """Where mjdrift keeps what it can rebuild (lookup tables built at first use):
    ``$MJDRIFT_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/mjdrift`` (``~/.cache/mjdrift``)."""
    own = os.environ.get("MJDRIFT_CACHE_DIR")
    if own:
        return Path(own)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mjdrift"


def default_calibration_out() -> Path:
    """``calibrate``'s default ``--out``: the checkout's ``primitives/`` (it rebuilds the shipped
    library), or for an installed copy ``user_data_dir()/primitives``, never site-packages."""
    if is_installed_copy():
        return user_data_dir() / "primitives"
    return _CHECKOUT_ROOT / "primitives"
