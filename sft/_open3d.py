"""The one place that imports Open3D.

Open3D's wheel links against ``libusb-1.0.so.0``, which a bare machine does not have. The
``libusb-package`` wheel ships that library; loading it with ``RTLD_GLOBAL`` before ``import open3d``
lets the dynamic loader resolve Open3D's dependency without any system package.
"""

from __future__ import annotations

import ctypes

__all__ = ["o3d"]


def _preload_libusb() -> None:
    try:
        import libusb_package
    except ImportError:  # a system libusb may still be there; let the Open3D import say otherwise
        return
    path = libusb_package.get_library_path()
    if path is not None:
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


_preload_libusb()

import open3d as o3d  # noqa: E402  (must follow the preload)

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
