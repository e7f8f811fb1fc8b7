"""Robot descriptions in xacro: expanded to a URDF with the ``xacro`` package (PyPI; ``pip install 'kinecal[xacro]'``).

``urdf_from_xacro(path, args, package_dirs)`` expands ``path`` with the xacro arguments ``args`` ({name: value},
from ``--xacro-arg name:=value``) and writes the URDF into kinecal's cache folder ($KINECAL_CACHE or
~/.cache/kinecal, sub-folder ``xacro``), named by the sha256 of its text, so a result that names it stays readable.
``$(find PKG)`` needs ROS's package index (ament_index_python) in the xacro package: here it resolves through
``package_dirs`` ({PKG: DIR}, from ``--package-dir PKG=DIR``), and a package that is not given is an XacroError
naming it; an argument without a value or default is an XacroError naming it and the flag that gives it.
"""
from __future__ import annotations

import hashlib
import os
import re

from .common import atomic_write
from .skeleton import ChainError

XACRO_SUFFIXES = (".xacro",)


class XacroError(ChainError):
    """A xacro file that cannot be expanded: missing package or argument, bad xacro, xacro not installed."""


class _MissingPackage(Exception):
    def __init__(self, package):
        super().__init__(package)
        self.package = package


def is_xacro(spec) -> bool:
    return isinstance(spec, str) and spec.endswith(XACRO_SUFFIXES)


def parse_xacro_args(items) -> dict:
    """{name: value} of ``name:=value`` texts (a list or one text); XacroError naming a malformed one."""
    out = {}
    for item in ([items] if isinstance(items, str) else list(items or ())):
        name, sep, value = str(item).partition(":=")
        if not sep or not name.strip() or not re.fullmatch(r"[A-Za-z_][\w\-.]*", name.strip()):
            raise XacroError(f"--xacro-arg '{item}': expected name:=value")
        out[name.strip()] = value
    return out


def parse_package_dirs(items) -> dict:
    """{package: absolute folder} of ``PKG=DIR`` texts; XacroError naming a malformed one or a missing folder."""
    out = {}
    for item in ([items] if isinstance(items, str) else list(items or ())):
        pkg, sep, folder = str(item).partition("=")
        if not sep or not pkg.strip() or not folder.strip():
            raise XacroError(f"--package-dir '{item}': expected PKG=DIR")
        if not os.path.isdir(folder):
            raise XacroError(f"--package-dir {item}: {folder} is not a folder")
        out[pkg.strip()] = os.path.abspath(folder)
    return out


def _cause(e):
    """The first exception in e's chain (xacro's ``exc`` attribute, __cause__, __context__) that is one of ours
    or an ArgException, else None."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, _MissingPackage) or type(e).__name__ == "ArgException":
            return e
        e = getattr(e, "exc", None) or e.__cause__ or e.__context__
    return None


def expand_xacro(path: str, args=None, package_dirs=None) -> str:
    """The URDF text of the xacro file `path` with the arguments `args` ({name: value} or name:=value texts) and
    ``$(find PKG)`` resolved through `package_dirs` ({PKG: DIR} or PKG=DIR texts)."""
    if not os.path.isfile(path):
        raise XacroError(f"xacro file not found: {path}")
    args = args if isinstance(args, dict) else parse_xacro_args(args)
    dirs = package_dirs if isinstance(package_dirs, dict) else parse_package_dirs(package_dirs)
    try:
        import xacro
        from xacro import substitution_args
    except ImportError:
        raise XacroError(f"{path}: a .xacro robot needs the xacro package: pip install 'kinecal[xacro]' (or pip "
                         "install xacro), or expand it yourself (xacro FILE > FILE.urdf)") from None

    def find(pkg):
        if pkg not in dirs:
            raise _MissingPackage(pkg)
        return dirs[pkg]

    # xacro's $(find) asks ament_index_python (ROS); ours reads --package-dir. Restored afterwards.
    saved = substitution_args._eval_find, substitution_args._eval_dict.get("find")
    substitution_args._eval_find = find
    substitution_args._eval_dict["find"] = find
    try:
        doc = xacro.process_file(path, mappings={k: str(v) for k, v in args.items()})
        return doc.toprettyxml(indent="  ")
    except Exception as e:  # xacro raises plain Exceptions (XacroException and whatever it wraps)
        cause = _cause(e)
        if isinstance(cause, _MissingPackage):
            given = ", ".join(sorted(dirs)) or "none"
            raise XacroError(f"{path}: $(find {cause.package}): package '{cause.package}' is not given; add "
                             f"--package-dir {cause.package}=DIR (the folder holding its files; given: {given})"
                             ) from None
        if cause is not None:  # ArgException(name)
            name = str(cause)
            raise XacroError(f"{path}: xacro argument '{name}' is used without a value (none given, and no "
                             f"default declared before its use); add --xacro-arg {name}:=VALUE") from None
        msg = re.sub(r"\s+", " ", str(e) or type(e).__name__).strip()
        raise XacroError(f"{path}: xacro could not expand it: {msg}") from None
    finally:
        substitution_args._eval_find = saved[0]
        if saved[1] is not None:
            substitution_args._eval_dict["find"] = saved[1]
        if isinstance(getattr(xacro, "all_includes", None), list):  # module state, grows with every file
            xacro.all_includes.clear()


def cache_folder() -> str:
    """Where expanded URDFs are written: $KINECAL_CACHE/xacro (default ~/.cache/kinecal/xacro)."""
    root = os.environ.get("KINECAL_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "kinecal")
    return os.path.join(root, "xacro")


def urdf_from_xacro(path: str, args=None, package_dirs=None) -> str:
    """Expand `path` (expand_xacro) and write the URDF to the cache folder, ``<sha256[:16]>/<name>.urdf`` (name:
    the xacro's file name without ``.xacro`` and ``.urdf``); returns its path. The same text is written once."""
    text = expand_xacro(path, args, package_dirs)
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    name = re.sub(r"(\.urdf)?\.xacro$", "", os.path.basename(path)) + ".urdf"
    out = os.path.join(cache_folder(), digest, name)
    if not os.path.isfile(out):
        atomic_write(out, lambda f: f.write(text))
    return out
