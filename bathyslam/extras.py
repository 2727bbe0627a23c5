"""Optional and heavy libraries, imported only where they are used.

`require` imports one and turns a missing package (or, for open3d, a missing system library)
into a one-line `BathyslamError` that names what to install.
"""

from __future__ import annotations

import importlib
import re
from types import ModuleType

from bathyslam.errors import BathyslamError

# module -> how to install it
INSTALL = {"open3d": "pip install open3d", "cv2": "pip install 'bathyslam[baselines]'",
           "map_closures": "pip install 'bathyslam[baselines]'",
           "GSFU.gsfu": "pip install 'bathyslam[formats]'",
           "KMALL.kmall": "pip install 'bathyslam[formats]'",
           "pyxtf": "pip install 'bathyslam[formats]'",
           "h5py": "pip install 'bathyslam[formats]'"}
# shared library (as the loader names it) -> the Debian package that has it
SYSTEM_PACKAGES = {"libusb-1.0": "libusb-1.0-0", "libGL": "libgl1", "libEGL": "libegl1",
                   "libX11": "libx11-6", "libgomp": "libgomp1"}


def available(module: str) -> bool:
    """Whether `module` imports here (installed, and its system libraries load)."""
    try:
        importlib.import_module(module)
    except (ImportError, OSError):
        return False
    return True


def require(module: str, what: str) -> ModuleType:
    """Import `module`, needed for `what`, or raise one line naming the package to install."""
    try:
        return importlib.import_module(module)
    except (ImportError, OSError) as err:  # OSError: a shared library some wheels load by hand
        library = _missing_library(str(err))
        if library is not None:
            raise BathyslamError(f"{what} needs {module}, which cannot load the system library "
                                 f"{library} (Debian/Ubuntu: apt-get install "
                                 f"{SYSTEM_PACKAGES.get(library, library)})") from None
        if isinstance(err, OSError):
            raise BathyslamError(f"{what} needs {module}, which cannot load: {err}") from None
        raise BathyslamError(f"{what} needs {module}: "
                             f"{INSTALL.get(module, f'pip install {module}')}") from None


def _missing_library(message: str) -> str | None:
    """'libusb-1.0' from 'libusb-1.0.so.0: cannot open shared object file', else None."""
    found = re.search(r"(lib[\w.+-]+?)\.so[.\d]*: cannot open shared object file", message)
    return found.group(1) if found else None
