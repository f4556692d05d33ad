"""Imports of heavy libraries that need care. Call these inside commands, never at module top level."""

from __future__ import annotations

_open3d = None


def import_open3d():
    """open3d, with libusb preloaded: open3d's wheels link libusb-1.0, which bare machines lack;
    the libusb-package wheel ships the library, loaded globally before open3d resolves its symbols."""
    global _open3d
    if _open3d is None:
        import ctypes

        try:
            import libusb_package

            path = libusb_package.get_library_path()
            if path is not None:
                ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
        except (ImportError, OSError):
            pass  # a system libusb may still be there; open3d's own import error then says what is missing
        import open3d

        _open3d = open3d
    return _open3d
