"""Import open3d on machines that lack the system libusb-1.0 it links against.

open3d's wheels link ``libusb-1.0.so.0``. The ``libusb-package`` wheel carries that library; loading it
with RTLD_GLOBAL first lets the dynamic linker satisfy open3d's dependency by its soname, so no system
package (and no root) is needed.
"""

from __future__ import annotations

import ctypes
import glob
import os
from types import ModuleType


def _preload_libusb() -> None:
    try:
        import libusb_package
    except ImportError:
        return
    for lib in sorted(glob.glob(os.path.join(os.path.dirname(libusb_package.__file__), "libusb*.so*"))):
        try:
            ctypes.CDLL(lib, mode=ctypes.RTLD_GLOBAL)
            return
        except OSError:
            continue


def import_open3d() -> ModuleType:
    """Return the open3d module, preloading a bundled libusb when the system has none."""
    try:
        import open3d
    except ImportError as exc:
        if "libusb" not in str(exc):
            raise ImportError(f"open3d is needed for prep: pip install 'tacocc[prep]' ({exc})") from None
        _preload_libusb()
        try:
            import open3d
        except ImportError as exc2:
            raise ImportError(
                f"open3d cannot load libusb-1.0 ({exc2}); install the system package libusb-1.0-0 "
                "or pip install libusb-package"
            ) from None
    return open3d
