"""Safe path resolution: a path named by a manifest or a source layout must stay inside its dataset root.

``resolve_inside(root, relative)`` for a local root resolves ``..`` and every symlink
(``os.path.realpath``) on both sides, then checks containment by path components, so ``/data/ego4d-old``
is not inside ``/data/ego4d`` and a symlink inside the root that points outside is an escape. Absolute
paths are accepted only when they resolve inside the root. The check is made when the path is
resolved; a symlink swapped afterwards is out of its reach.

For an object-store root (``s3://bucket/prefix``) containment is lexical: object stores have no
symlinks, so ``..`` is folded away by the components and the result must still lie under the root's
key prefix. An absolute local path is always an escape there; a URI is accepted only when it lies under
the root (same scheme, bucket and prefix).
"""

from __future__ import annotations

import os
import posixpath

from pipeline import storage
from pipeline.errors import BadInput


def resolve_inside(root: str | os.PathLike, relative: str | os.PathLike) -> str:
    """Absolute real path (or URI) of ``relative`` under ``root``; BadInput ``path_escape`` if it leaves the root.

    Also BadInput ``bad_path`` for an empty path or one holding a NUL byte.
    """
    root_s, rel_s = os.fspath(root), os.fspath(relative)
    if not rel_s or "\x00" in rel_s:
        raise BadInput("bad_path", f"{root_s}: invalid path {rel_s!r} (empty or contains NUL)", rel_s)
    if storage.is_remote(root_s):
        return _resolve_uri(root_s, rel_s)
    real_root = os.path.realpath(root_s)
    candidate = rel_s if os.path.isabs(rel_s) else os.path.join(real_root, rel_s)
    real = os.path.realpath(candidate)
    if not _within(real_root, real):
        lexical = os.path.normpath(candidate)
        how = "through a symlink" if _within(real_root, lexical) else "by '..' or an absolute path"
        raise BadInput(
            "path_escape", f"{rel_s}: resolves to {real}, outside the dataset root {real_root} (escapes {how})", rel_s
        )
    return real


def relative_to_root(root: str, resolved: str) -> str:
    """The '/'-separated path of ``resolved`` (a result of :func:`resolve_inside`) relative to ``root``."""
    if storage.is_remote(root):
        return resolved[len(root.rstrip("/")) + 1 :]
    return os.path.relpath(resolved, os.path.realpath(root)).replace(os.sep, "/")


def _resolve_uri(root: str, rel: str) -> str:
    scheme, rest = root.rstrip("/").split("://", 1)
    base = "/" + rest  # '/bucket/prefix': normpath must not climb above the bucket
    if storage.is_remote(rel):
        r_scheme, r_rest = rel.split("://", 1)
        candidate = "/" + r_rest if r_scheme == scheme else None
    elif rel.startswith("/"):
        candidate = None  # a local absolute path never lies in an object store
    else:
        candidate = base + "/" + rel
    lexical = posixpath.normpath(candidate) if candidate is not None else None
    if lexical is None or not (lexical == base or lexical.startswith(base + "/")):
        shown = f"{scheme}:/{lexical}" if lexical is not None else rel
        raise BadInput(
            "path_escape",
            f"{rel}: resolves to {shown}, outside the dataset root {root} (escapes by '..' or an absolute path)",
            rel,
        )
    return f"{scheme}:/{lexical}"


def _within(root: str, path: str) -> bool:
    try:
        return os.path.commonpath([root, path]) == root
    except ValueError:  # different drives (Windows), or mixed absolute/relative
        return False
